"""Contact through the IPC Toolkit (ipctk): collision mesh, barrier, CCD, friction.

One ``ContactSystem`` per model. The collision mesh holds every simulated body's
surface (vertices first, in model order) followed by the triangle-mesh obstacles'
vertices; analytic planes are ipctk Hyperplanes. A filter blocks pairs within one body
(stiff bodies cannot self-collide at these scales: self-contact is a scene option the
toolkit does not model) and pairs between static obstacles.

The barrier is what ipctk computes: its clamped log barrier in *squared* distances,
b(d^2) = -(d^2 - dhat^2)^2 ln(d^2 / dhat^2) for d < dhat [m^4], summed over active pairs
(no area weighting) and scaled by the ``BarrierPotential``'s stiffness. The simulator's
kappa is physical [J/m^4 per pair]: the barrier energy is kappa * B [J], and a step enters it
into the incremental potential as weight * kappa (``barrier(weight * kappa)``), like every
other physical term. The lagged friction potential is built from that barrier's normal forces.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

CCD_MAX_ITERATIONS = 100_000
"""Tight-Inclusion CCD's iteration cap per query (ipctk's default: 1e7). A query that reaches it
returns the lower bound of its earliest interval: a smaller, still collision-free step. At the
default a grazing query can take seconds; at 1e5 ordinary queries return what the default does,
while lower caps shorten ordinary steps too (docs/reliability.md#6-stability-suite)."""


@dataclass
class ContactGeometry:
    """Static description of what can touch (part of the model)."""

    planes: list  # [(normal (3,), point (3,))]
    obstacle_vertices: np.ndarray  # (K, 3) [m] rest positions of mesh obstacles
    obstacle_faces: np.ndarray  # (G, 3) into obstacle_vertices
    multi_body: bool


class ContactSystem:
    def __init__(self, body_vertices: np.ndarray, body_faces: np.ndarray, face_body: np.ndarray,
                 geom: ContactGeometry, dhat: float):
        import ipctk

        self.ipctk = ipctk
        self.ccd = ipctk.TightInclusionCCD(max_iterations=CCD_MAX_ITERATIONS)
        self.N = len(body_vertices)
        self.K = len(geom.obstacle_vertices)
        self.dhat = float(dhat)
        faces = np.concatenate([body_faces, geom.obstacle_faces + self.N]).astype(np.int32)
        full = np.concatenate([body_vertices, geom.obstacle_vertices]) if self.K else body_vertices
        edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1), axis=0)
        self.mesh = ipctk.CollisionMesh.build_from_full_mesh(np.asfortranarray(full), np.asfortranarray(edges.astype(np.int32)),
                                                             np.asfortranarray(faces))
        n_dyn = int(np.unique(body_faces).size)  # body surface vertices come first in the collision mesh
        filt = ipctk.make_connected_components_filter(np.asfortranarray(self.mesh.faces))
        if self.K:
            filt = filt & ipctk.make_static_obstacle_filter(n_dyn)
        self.mesh.can_collide = filt
        self.mesh.planes = [ipctk.Hyperplane(np.asarray(n, float) / np.linalg.norm(n), np.asarray(p, float))
                            for n, p in geom.planes]
        self.n_dyn = n_dyn
        owner = np.full(self.N + self.K, -1, np.int64)  # body index per full vertex; -1: mesh obstacle
        owner[np.asarray(body_faces).ravel()] = np.repeat(np.asarray(face_body, np.int64), 3)
        self.vertex_owner = owner[np.asarray(self.mesh.to_full_vertex_id(), np.int64).ravel()]
        """per collision-mesh vertex: its body's index, or -1 for a mesh-obstacle vertex"""
        self.broad_phase = ipctk.LBVH() if (self.K or geom.multi_body) else None
        self.obstacle_positions = geom.obstacle_vertices.copy()
        self.psd_method = ipctk.PSDProjectionMethod.CLAMP
        self.collision_set_type = None
        self.area_weighting = False

    # ---- positions ------------------------------------------------------------------
    def collision_vertices(self, q: np.ndarray, obstacle=None) -> np.ndarray:
        ob = self.obstacle_positions if obstacle is None else obstacle
        full = np.concatenate([q, ob]) if self.K else q
        return np.asfortranarray(self.mesh.vertices(np.asfortranarray(full)))

    # ---- broad phase / CCD ----------------------------------------------------------
    def candidates(self, V0: np.ndarray, V1: np.ndarray | None = None):
        c = self.ipctk.Candidates()
        bp = self.broad_phase or self.ipctk.LBVH()
        if V1 is None:
            c.build(self.mesh, V0, self.dhat, broad_phase=bp)
        else:
            c.build(self.mesh, V0, V1, self.dhat, broad_phase=bp)
        return c

    def max_step(self, cands, V0: np.ndarray, V1: np.ndarray) -> float:
        """Largest fraction of the linear step V0 -> V1 that is collision free (CCD)."""
        if cands.empty():
            return 1.0
        return float(cands.compute_collision_free_stepsize(self.mesh, V0, V1, 0.0, self.ccd))

    def collisions(self, cands, V: np.ndarray):
        col = self.ipctk.NormalCollisions()
        if self.collision_set_type is not None:
            col.collision_set_type = self.collision_set_type
            col.use_area_weighting = self.area_weighting
        col.build(cands, self.mesh, V, self.dhat)
        return col

    def min_distance(self, col, V: np.ndarray) -> float:
        """Smallest distance among active pairs [m] (inf if none within dhat)."""
        if col.empty():
            return float("inf")
        return float(np.sqrt(col.compute_minimum_distance(self.mesh, V)))  # ipctk returns d^2

    def touching_pairs(self, col, V: np.ndarray) -> set[tuple[int, int]]:
        """Which things the collisions ``col`` at collision-mesh positions ``V`` are between:
        sorted pairs of owners, a body by its index (0, 1, ...), the mesh obstacles as -1,
        plane k as -2 - k (a vertex within dhat of the plane: ipctk's plane-vertex pairs)."""
        out: set[tuple[int, int]] = set()
        if col.empty():
            return out
        own = self.vertex_owner
        for j, p in enumerate(self.mesh.planes):
            d = (V - np.asarray(p.origin(), float)) @ np.asarray(p.normal(), float)
            for b in np.unique(own[(d < self.dhat) & (own >= 0)]):
                out.add((-2 - j, int(b)))
        E, F = self.mesh.edges, self.mesh.faces
        for i in range(len(col)):
            if col.is_plane_vertex(i):
                continue
            # (no reference to col[i] may outlive col: pybind11 hands out internal references)
            ids = np.asarray(col[i].vertex_ids(E, F)).ravel()
            owners = sorted({int(own[v]) for v in ids if v >= 0})
            out.add((owners[0], owners[-1]))
        return out

    def all_distances_positive(self, V: np.ndarray) -> bool:
        return not self.ipctk.has_intersections(self.mesh, V)

    # ---- barrier --------------------------------------------------------------------
    def barrier(self, kappa: float):
        return self.ipctk.BarrierPotential(self.dhat, kappa)

    def barrier_value(self, pot, col, V) -> float:
        return 0.0 if col.empty() else float(pot(col, self.mesh, V))

    def to_full_grad(self, g_col: np.ndarray) -> np.ndarray:
        """Collision-mesh gradient -> body vertex gradient (N, 3)."""
        full = self.mesh.to_full_dof(g_col)
        return np.asarray(full[: 3 * self.N]).reshape(self.N, 3)

    def to_full_hess(self, H_col: sp.spmatrix) -> sp.csc_matrix:
        full = self.mesh.to_full_dof(H_col)
        n = 3 * self.N
        return sp.csc_matrix(full)[:n, :n]

    def barrier_grad(self, pot, col, V) -> np.ndarray:
        if col.empty():
            return np.zeros((self.N, 3))
        return self.to_full_grad(pot.gradient(col, self.mesh, V))

    def barrier_hess(self, pot, col, V) -> sp.csc_matrix | None:
        if col.empty():
            return None
        H = pot.hessian(col, self.mesh, V, self.psd_method)
        return self.to_full_hess(H)

    # ---- adaptive barrier stiffness (IPC, Li et al. 2020, via ipctk) ----------------
    def initial_kappa(self, pot_unit, col, V, grad_energy: np.ndarray, average_mass: float, bbox_diag: float):
        """(kappa, kappa_max) balancing the barrier against the rest of the energy."""
        if col.empty():
            g_b = np.zeros(self.mesh.ndof)
        else:
            g_b = pot_unit.gradient(col, self.mesh, V)
        g_e = np.asarray(self.mesh.vertices(np.asfortranarray(
            np.concatenate([grad_energy, np.zeros((self.K, 3))]) if self.K else grad_energy))).reshape(-1)
        return self.ipctk.initial_barrier_stiffness(bbox_diag, pot_unit.barrier, self.dhat, average_mass, g_e, g_b)

    # ---- friction (lagged) ----------------------------------------------------------
    def friction_collisions(self, col, V_lag, pot, mu: float):
        tc = self.ipctk.TangentialCollisions()
        if not col.empty() and mu > 0:
            tc.build(self.mesh, V_lag, col, pot, mu)
        return tc
