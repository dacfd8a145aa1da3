"""Tet mesh container: orientation, outward surface, validation, tetgen and meshio round trips."""
import numpy as np
import pytest
import trimesh

from rbadv.mesh.tetmesh import TetMesh, validate_mesh

from rbadv.mesh.tetgen import tetrahedralize

from rbadv.mesh.io import read_tet_mesh, write_tet_mesh

from simhelpers import grid_box


def test_surface_faces_point_outward():
    """The extracted surface encloses a positive volume (outward normals) equal to the tets' volume."""
    m = grid_box(size=(0.1, 0.2, 0.3), cells=(2, 2, 3))
    tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert tm.is_watertight
    assert tm.volume == pytest.approx(0.1 * 0.2 * 0.3, rel=1e-12)
    assert m.volumes.sum() == pytest.approx(0.006, rel=1e-12)


def test_tetrahedralize_honours_max_volume():
    """TetGen's max volume controls the tet count (smaller bound -> more tets)."""
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    coarse = tetrahedralize(s.vertices, s.faces, max_volume=1e-4)
    fine = tetrahedralize(s.vertices, s.faces, max_volume=1e-6)
    assert fine.num_tets > 5 * coarse.num_tets
    assert fine.volumes.max() <= 1.5e-6  # TetGen treats the bound loosely (docs/measurements/tests.md)
    validate_mesh(fine)


def test_meshio_round_trip(tmp_path):
    """A tet mesh written through meshio reads back identical."""
    m = grid_box(cells=(2, 1, 1))
    write_tet_mesh(tmp_path / "m.vtu", m)
    r = read_tet_mesh(tmp_path / "m.vtu")
    assert np.array_equal(r.tets, m.tets) and np.allclose(r.vertices, m.vertices)


def test_validation_errors():
    """Degenerate tets and non-manifold surfaces are refused with a clear message."""
    m = grid_box(cells=(1, 1, 1))
    v = m.vertices.copy()
    t = m.tets.copy()
    v[t[0, 3]] = v[t[0, 0]] + 0.5 * (v[t[0, 1]] - v[t[0, 0]]) + 0.5 * (v[t[0, 2]] - v[t[0, 0]])
    with pytest.raises(ValueError, match="degenerate"):
        validate_mesh(TetMesh(v, t))
    with pytest.raises(ValueError, match="range"):
        validate_mesh(TetMesh(m.vertices, np.array([[0, 1, 2, 99]])))
    with pytest.raises(ValueError, match="manifold"):
        validate_mesh(TetMesh(m.vertices, np.concatenate([m.tets, m.tets[:1]])))
    with pytest.raises(ValueError, match="max_volume"):
        tetrahedralize(m.vertices, m.faces, max_volume=-1.0)
