"""What the fabrication tests share: a glass ball with a random field on its reference's moments."""
from __future__ import annotations

import pytest


def glass_ball(seed: int):
    """A 600-tet glass ball (r 0.121 m), its moment matrix and reference moments, and a random
    field in the default bounds projected exactly onto them."""
    from rbadv.field.material_field import MaterialBounds, MaterialField
    from rbadv.mesh.generators.sphere import sphere
    from rbadv.moments.matrix import moment_matrix
    from rbadv.moments.projection import project_material_field

    mesh = sphere(0.121, 600)
    A = moment_matrix(mesh.vertices, mesh.tets)
    m_ref = A @ (2500.0 * mesh.volumes)
    bounds = MaterialBounds()
    raw = MaterialField.random(mesh.num_tets, bounds, seed=seed)
    fld, _ = project_material_field(raw, mesh.vertices, mesh.tets, bounds, m_ref, A=A, volumes=mesh.volumes)
    return mesh, A, m_ref, fld


@pytest.fixture(scope="session")
def glass_ball_field():
    """``glass_ball`` as a fixture: call it with a seed."""
    return glass_ball
