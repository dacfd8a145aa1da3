"""Deterministic tet-mesh generators for the paper's scenes (sphere, cube, star, bunny,
bat, baseball) and for a user's surface file, each tetrahedralised by TetGen to a target
tet count (±15 %) and checked for orientation, a closed surface and tet quality.

``generate(name, **params)`` dispatches by name and caches results under
``<repo>/.cache/meshes``.
"""
from rbadv.mesh.generators.bat import bat, bat_handle_vertices
from rbadv.mesh.generators.box import box
from rbadv.mesh.generators.bunny import bunny
from rbadv.mesh.generators.from_file import from_surface_file
from rbadv.mesh.quality import DEFAULT_BOUND, QualityBound, check_quality, tet_quality
from rbadv.mesh.generators.registry import GENERATOR_VERSION, GENERATORS, generate
from rbadv.mesh.generators.sphere import baseball, sphere
from rbadv.mesh.generators.star import star

__all__ = [
    "DEFAULT_BOUND", "GENERATORS", "GENERATOR_VERSION", "QualityBound", "baseball", "bat",
    "bat_handle_vertices", "box", "bunny", "check_quality", "from_surface_file", "generate",
    "sphere", "star", "tet_quality",
]
