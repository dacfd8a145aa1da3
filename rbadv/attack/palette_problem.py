"""The attack over a palette: which material each tet is built from is fixed, its infill is the action.

Made by ``make_palette_problem`` from an ``AttackProblem`` and a continuous field: the field is
rounded onto the palette (``rbadv.fabrication.assignment.assign_palette``: exact moments, every
material's region manifold), and the attack then varies the infill fraction phi of the infilled
tets, x in [-1, 1] per tet mapping linearly onto [infill_min, 1]. Every evaluation projects the
tets' masses phi rho_s V onto the reference's ten moments inside the infill's range (solids and
voids fixed), so every iterate is an object that can be printed and that the rigid engines cannot
tell from the reference; its gradient goes through the projection's Jacobian (active set, as in
``rbadv.moments.jacobian``) and Gibson-Ashby's E* = C phi^n E_s (docs/design.md, "Palettes").
"""
from __future__ import annotations

import numpy as np
import torch

from rbadv.attack.problem import AttackProblem, PreparedField
from rbadv.fabrication.assignment import PaletteAssignment, _mass_box
from rbadv.fabrication.palette import AIR_DENSITY
from rbadv.moments.jacobian import _ProjectionJacobian, row_space_basis, value_with_gradient
from rbadv.moments.matrix import body_size
from rbadv.moments.projection import project_moments


class PaletteProblem(AttackProblem):
    """An ``AttackProblem`` whose action is the infill of a fixed palette assignment (module doc).
    Made by :func:`make_palette_problem`, not by its constructor."""

    assignment: PaletteAssignment

    def _set_assignment(self, assignment: PaletteAssignment) -> None:
        pal = assignment.palette
        self.assignment = assignment
        self.palette = pal
        S = len(pal.materials)
        idx = assignment.index
        self.infilled = np.isin(idx, [k for k in range(S) if pal.materials[k].infill])
        self.rho_s = np.array([m.rho for m in pal.materials] + [AIR_DENSITY])[idx]
        self.w_lo, self.w_hi = _mass_box(pal, idx, self.volumes)
        self._length = body_size(self.mesh.vertices)
        from rbadv.fabrication.export import palette_bounds

        self._field_bounds = palette_bounds(pal)
        for s in self.starts:  # the perturbed starts share the mesh, so the assignment
            s.__class__ = PaletteProblem
            s._set_assignment(assignment)

    # ------------------------------------------------------------------ action <-> infill
    @property
    def shape(self) -> tuple[int, int]:
        return int(self.infilled.sum()), 1

    @property
    def fields(self) -> tuple[str, ...]:
        return ("E", "nu", "rho", "alpha", "viscosity")

    @property
    def action_fields(self) -> tuple[str, ...]:
        return ("infill",)

    @property
    def field_bounds(self):
        return self._field_bounds

    def infill_of(self, x: np.ndarray) -> np.ndarray:
        """(T,) infill of action x (n, 1): infilled tets from x, the others 1."""
        lo = self.palette.infill_min
        phi = np.ones(self.num_tets)
        phi[self.infilled] = lo + 0.5 * (np.asarray(x, dtype=np.float64)[:, 0] + 1.0) * (1.0 - lo)
        return phi

    def action_of(self, infill: np.ndarray) -> np.ndarray:
        """The action (n, 1) of a (T,) infill (clipped to [-1, 1] against rounding only)."""
        lo = self.palette.infill_min
        x = 2.0 * (np.asarray(infill)[self.infilled] - lo) / (1.0 - lo) - 1.0
        return np.clip(x, -1.0, 1.0)[:, None]

    def check_action(self, action) -> np.ndarray:
        a = np.asarray(action)
        n = self.shape[0]
        if a.shape != (n, 1):
            raise ValueError(f"action: expected shape ({n}, 1) (the infill of the {n} infilled tets), got {a.shape}")
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"action: expected a float array, got dtype {a.dtype}")
        a = a.astype(np.float64)
        bad = ~(np.abs(a) <= 1.0)
        if bad.any():
            i = int(np.argwhere(bad)[0][0])
            raise ValueError(f"action: {int(bad.sum())} entries outside the allowed range [-1, 1] or not finite"
                             f" (first: infilled tet {i}, value {a[i, 0]!r})")
        return a

    def _field(self, phi: np.ndarray):
        from rbadv.field.material_field import MaterialField

        e = self.palette.effective(self.assignment.index, phi)
        return MaterialField(e["E"], e["nu"], e["rho"], e["alpha"], e["viscosity"])

    def prepare(self, action) -> PreparedField:
        x = self.check_action(action)
        phi0 = self.infill_of(x)
        w0 = np.clip(self.rho_s * phi0 * self.volumes, self.w_lo, self.w_hi)
        proj = project_moments(w0, self.A, self.m_ref, self.w_lo, self.w_hi, length=self._length)
        phi = np.where(self.infilled, np.clip(proj.w / (self.rho_s * self.volumes), self.palette.infill_min, 1.0), 1.0)
        fld = self._field(phi)
        m = self.A @ fld.per_tet_mass(self.volumes)
        return PreparedField(x, self._field(phi0), fld, proj, m, (m - self.m_ref) / self.scales, 0.0)

    def normalised(self, prep: PreparedField) -> np.ndarray:
        return self.action_of(self.infill_from_field(prep.field))

    def infill_from_field(self, fld) -> np.ndarray:
        """(T,) infill of a field this problem made (its density over the solid's)."""
        return np.where(self.infilled, fld.rho / self.rho_s, 1.0)

    def parts(self, prep: PreparedField, xt: torch.Tensor) -> dict:
        pal = self.palette
        lo = pal.infill_min
        V = torch.from_numpy(self.volumes)
        rho_s = torch.from_numpy(self.rho_s)
        fill = torch.from_numpy(self.infilled)
        phi0 = torch.ones(self.num_tets, dtype=torch.float64)
        phi0 = phi0.masked_scatter(fill, lo + 0.5 * (xt[:, 0] + 1.0) * (1.0 - lo))
        w0 = torch.where(fill, rho_s * phi0 * V, torch.from_numpy(self.w_lo))
        proj = prep.projection
        free = (proj.z >= self.w_lo) & (proj.z <= self.w_hi) & (self.w_lo < self.w_hi)
        w = _ProjectionJacobian.apply(w0, torch.from_numpy(proj.w), free, row_space_basis(self.A, free))
        phi = torch.where(fill, w / (rho_s * V), torch.ones_like(w))
        idx = self.assignment.index
        S = len(pal.materials)
        solid = idx < S
        tab = {k: torch.from_numpy(np.array([getattr(m, k) for m in pal.materials] + [0.0])[idx])
               for k in ("E", "viscosity")}
        scale = pal.infill_coefficient * phi**pal.infill_exponent
        expr = dict(E=tab["E"] * scale, rho=rho_s * phi, viscosity=tab["viscosity"] * scale)
        out = {}
        for k in self.fields:
            val = torch.from_numpy(np.asarray(getattr(prep.field, k), dtype=np.float64))
            if k in expr:
                e = torch.where(torch.from_numpy(solid), expr[k], val)  # voids: constants
                out[k] = value_with_gradient(e, val)
            else:
                out[k] = val
        return out

    def save_field(self, fld, path) -> None:
        """The object as ``rbadv export`` writes it (palette bounds and name: ``rbadv evaluate`` takes it)."""
        from rbadv.fabrication.export import save_object_field

        from rbadv.moments.matrix import relative_moment_errors

        phi = self.infill_from_field(fld)
        m = self.A @ (self.palette.density(self.assignment.index, phi) * self.volumes)
        a = PaletteAssignment(self.palette, self.assignment.index, phi, relative_moment_errors(m, self.m_ref, self.scales),
                              self.assignment.smoothing, self.assignment.manifold_changes)
        save_object_field(path, a, a.infill)
        a.save(str(path).replace("_field.npz", "_assignment.npz"))


def make_palette_problem(problem: AttackProblem, palette, field, *, smoothing: int = 2) -> PaletteProblem:
    """``problem`` (consumed) made the palette attack of ``field`` rounded onto ``palette``."""
    from rbadv.fabrication.assignment import assign_palette

    a = assign_palette(field, palette, problem.mesh.vertices, problem.mesh.tets, problem.m_ref, smoothing=smoothing)
    problem.__class__ = PaletteProblem
    problem._set_assignment(a)
    return problem
