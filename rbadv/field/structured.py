"""Structured material fields: hand-designed, moment-exact starting points for an attack.

``porous``: uniform, at the largest density and the occupancy that gives the reference's mass
per volume (``porous_field``): the softest body with the reference's mass distribution.

``rattle``: a stiff skin, a soft and nearly empty layer, and a dense stiff core that shares no
vertex with the skin, so that the core hangs in the layer. At an impact the skin stops while
the core keeps its momentum, and the body leaves the obstacle with less of it (the ball's
rebound and demo: docs/results.md). For that the layer must be softer than the core's inertia
over one step, k < m / h².

The field: skin and core at the largest E, the layer at the smallest E and occupancy
``alpha_soft`` (reference density), every tet at the reference's Poisson ratio; the skin's and
the core's densities are solved for the reference's mass and trace of the second moment, and
the result is projected onto all ten moments (``project_material_field``). A mesh too coarse
to hold a core apart from the skin, or densities outside the bounds, raise ``ValueError``
naming the parameter and what would be needed.
"""
from __future__ import annotations

import numpy as np

from rbadv.field.material_field import MaterialBounds, MaterialField

STRUCTURED = ("rattle", "porous")


def rattle_parts(tets: np.ndarray, surface_vertices: np.ndarray, num_vertices: int, skin: int = 2):
    """Boolean masks (skin, layer, core) over the tets: skin = tets with at least ``skin`` vertices
    on the surface, core = tets with no vertex of a skin tet, layer = the rest."""
    if skin not in (1, 2, 3):
        raise ValueError(f"skin: {skin!r} is not 1, 2 or 3 (surface vertices a skin tet has at least)")
    T = np.asarray(tets)
    on = np.zeros(num_vertices, bool)
    on[np.asarray(surface_vertices)] = True
    skin_t = on[T].sum(1) >= skin
    near = np.zeros(num_vertices, bool)
    near[T[skin_t].ravel()] = True
    core = ~near[T].any(1)
    return skin_t, ~skin_t & ~core, core


def rattle_field(mesh, bounds: MaterialBounds, reference, *, alpha_soft: float = 0.02, skin: int = 2):
    """The rattle field on ``mesh`` (a ``TetMesh``) for the uniform ``reference`` (E, nu, rho) within
    ``bounds``; returns (MaterialField, MomentProjection record)."""
    from rbadv.moments.matrix import moment_matrix
    from rbadv.moments.projection import project_material_field

    if not bounds.optimise_alpha:
        raise ValueError("rattle: the scene keeps alpha = 1 (bounds.optimise_alpha = false); a rattle needs a"
                         " low-occupancy layer")
    a_lo, a_hi = bounds.range("alpha")
    if not (np.isfinite(alpha_soft) and a_lo <= alpha_soft <= a_hi):
        raise ValueError(f"alpha_soft: {alpha_soft!r} outside the allowed range [{a_lo:g}, {a_hi:g}]")
    X, T, V = mesh.vertices, mesh.tets, mesh.volumes
    skin_t, layer, core = rattle_parts(T, mesh.surface_vertices, len(X), skin)
    if not core.any() or not layer.any():
        raise ValueError(f"rattle: with skin = {skin} the mesh ({len(T)} tets) has no core apart from its skin"
                         f" (core tets {int(core.sum())}, layer tets {int(layer.sum())}); a larger skin (up to 3:"
                         " fewer skin tets) or a finer mesh")
    E_lo, E_hi = bounds.range("E")
    r_lo, r_hi = bounds.range("rho")
    n = len(T)
    E = np.where(layer, E_lo, E_hi)
    nu = np.full(n, float(reference.nu))
    alpha = np.where(layer, float(alpha_soft), 1.0)
    rho = np.full(n, float(reference.rho))
    # skin and core densities for the reference's mass and trace of the second moment
    ctr = X[T].mean(1)
    c0 = (V[:, None] * ctr).sum(0) / V.sum()
    r2 = ((ctr - c0) ** 2).sum(1)
    w_layer = rho[layer] * alpha[layer] * V[layer]
    A2 = np.array([[V[core].sum(), V[skin_t].sum()], [(V * r2)[core].sum(), (V * r2)[skin_t].sum()]])
    b2 = np.array([reference.rho * V.sum() - w_layer.sum(), reference.rho * (V * r2).sum() - (w_layer * r2[layer]).sum()])
    rho_core, rho_skin = np.linalg.solve(A2, b2)
    for name, v in (("core", rho_core), ("skin", rho_skin)):
        if not r_lo <= v <= r_hi:
            raise ValueError(f"rattle: the {name} would need rho = {v:.6g} kg/m^3, outside the allowed range"
                             f" [{r_lo:g}, {r_hi:g}] (skin = {skin}, alpha_soft = {alpha_soft:g})")
    rho[core], rho[skin_t] = rho_core, rho_skin
    raw = MaterialField(E, nu, rho, alpha, _viscosity(bounds, reference, n))
    m_ref = moment_matrix(X, T) @ (np.full(n, float(reference.rho)) * V)
    return project_material_field(raw, X, T, bounds, m_ref, volumes=V)


def porous_field(num_tets: int, bounds: MaterialBounds, reference, *, E: float | None = None) -> MaterialField:
    """The uniform porous body: the largest density with occupancy alpha = rho_ref / rho_max, so
    rho alpha is the reference's in every tet (all ten moments equal by construction), Young's
    modulus ``E`` (default the smallest) and the reference's Poisson ratio: stiffness E alpha³
    (2.5e9 x 0.011 = 2.7e7 Pa for rho_ref 2500, rho_max 11300): its contacts last longer and
    take energy out of the rebound (the bunny's and the cubes': docs/results.md)."""
    if not bounds.optimise_alpha:
        raise ValueError("porous: the scene keeps alpha = 1 (bounds.optimise_alpha = false)")
    E_lo, E_hi = bounds.range("E")
    E = E_lo if E is None else float(E)
    if not (np.isfinite(E) and E_lo <= E <= E_hi):
        raise ValueError(f"E: {E:g} outside the allowed range [{E_lo:g}, {E_hi:g}] Pa")
    r_lo, r_hi = bounds.range("rho")
    a_lo, _ = bounds.range("alpha")
    alpha = float(reference.rho) / r_hi
    if not a_lo <= alpha <= 1.0:
        raise ValueError(f"porous: occupancy rho_ref / rho_max = {alpha:.6g} outside [{a_lo:g}, 1]")
    eta = _viscosity(bounds, reference, 1)
    return MaterialField.uniform(num_tets, E, float(reference.nu), r_hi, alpha, None if eta is None else eta[0])


def is_spec(spec) -> bool:
    """Whether ``spec`` names a structured field (``rattle...``/``porous...``) rather than a file
    (an existing file of that name wins)."""
    from pathlib import Path

    return isinstance(spec, str) and spec.split(":")[0] in STRUCTURED and not Path(spec).exists()


def parse_spec(spec: str) -> tuple[str, dict]:
    """``rattle[:ALPHA[:SKIN]]`` or ``porous[:E]`` -> (kind, kwargs)."""
    parts = spec.split(":")
    usage = "rattle[:ALPHA[:SKIN]] or porous[:E]"
    if parts[0] not in STRUCTURED or len(parts) > (3 if parts[0] == "rattle" else 2):
        raise ValueError(f"structured field: {spec!r} is not {usage}")
    kw = {}
    try:
        if parts[0] == "porous":
            if len(parts) > 1:
                kw["E"] = float(parts[1])
        else:
            if len(parts) > 1:
                kw["alpha_soft"] = float(parts[1])
            if len(parts) > 2:
                kw["skin"] = int(parts[2])
    except ValueError:
        raise ValueError(f"structured field: {spec!r} is not {usage} (ALPHA, E numbers, SKIN 1-3)") from None
    return parts[0], kw


def _viscosity(bounds: MaterialBounds, reference, num_tets: int):
    """The reference's viscosity in every tet where the bounds make it a field (None elsewhere);
    ValueError if the reference's lies outside them."""
    if not bounds.optimise_viscosity:
        return None
    v = float(reference.viscosity)
    if not bounds.viscosity_min <= v <= bounds.viscosity_max:
        raise ValueError(f"bounds.viscosity: the reference's {v:g} Pa s lies outside [{bounds.viscosity_min:g},"
                         f" {bounds.viscosity_max:g}] Pa s")
    return np.full(num_tets, v)


