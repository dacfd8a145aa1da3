"""Tet meshes: the container (``tetmesh``), files (``io``), surface repair (``repair``), the one
TetGen wrapper (``tetgen``), quality checks and the scenes' generators (``generators``)."""
from rbadv.mesh.tetmesh import TetMesh, orient_tets, signed_volumes, surface_faces, validate_mesh

__all__ = ["TetMesh", "orient_tets", "signed_volumes", "surface_faces", "validate_mesh"]
