"""The drop test: a sphere dropped onto the plane z = 0 (the benchmark and smoke test)."""
from __future__ import annotations

import numpy as np

from rbadv.sim.model import BodySpec, Plane, SimOptions, build_model
from rbadv.sim.simulator import Material, Simulator


def sphere_mesh(radius: float, target_tets: int):
    """A tetrahedralised sphere near ``target_tets`` tets (``rbadv.mesh.generators``)."""
    from rbadv.mesh.generators import generate

    return generate("sphere", radius=radius, target_tets=target_tets)


def drop_simulator(*, radius=0.121, target_tets=9000, height=0.02, speed=5.0, E=6.5e10, nu=0.3, rho=2500.0,
                   options: SimOptions | None = None) -> Simulator:
    """Sphere of ``radius`` whose lowest point starts ``height`` above z = 0, moving down at ``speed``."""
    m = sphere_mesh(radius, target_tets)
    zmin = m.vertices[:, 2].min()
    m = m.transformed(translation=[0.0, 0.0, height - zmin])
    model = build_model([BodySpec("sphere", m, velocity=np.array([0.0, 0.0, -speed]))],
                        planes=[Plane(np.array([0.0, 0.0, 1.0]), np.zeros(3), name="ground")],
                        options=options or SimOptions())
    return Simulator(model, Material.uniform(model.num_tets, E, nu, rho))
