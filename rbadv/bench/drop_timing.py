"""The timed sphere drop: the forward simulator's benchmark (DESIGN/issue 2).

A sphere of radius 0.121 m with about ``tets`` tets (E = 6.5e10 Pa, nu = 0.3, rho = 2500 kg/m^3)
starts 2 cm above z = 0 moving down at 5 m/s; ``steps`` output steps of ``h`` (0.25 s at the
defaults), BDF-2. Every factorisation is timed; the figures are the run's Newton iterations, the
median iteration and factorisation, the phases' split, and the ratios the targets are read from.
Moved here unchanged from ``scripts/bench_sim.py`` (which writes them as JSON);
``scripts/bench_attack.py`` runs it in its own process after the attack iterations.
"""
from __future__ import annotations

import time

import numpy as np


def time_drop(tets: int = 9000, steps: int = 25, h: float = 0.01, linear_solver: str = "auto",
              factor_reuse_cg: int | None = None, threads: int = 0) -> dict:
    """Run the drop and return its figures (``scripts/bench_sim.py``'s JSON). ``factor_reuse_cg``:
    SimOptions.factor_reuse_cg (None: the simulator's; 0: factorise every Newton iteration);
    ``threads``: torch threads (0: leave torch's setting)."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    from rbadv.sim.drop import drop_simulator
    from rbadv.sim.model import SimOptions

    kw = {} if factor_reuse_cg is None else dict(factor_reuse_cg=factor_reuse_cg)
    sim = drop_simulator(target_tets=tets, options=SimOptions(h=h, linear_solver=linear_solver, **kw))
    mdl = sim.model
    fact_ms = []
    solver = sim.solver
    orig = solver.factorize

    def timed(A, v):
        t0 = time.perf_counter()
        orig(A, v)
        fact_ms.append((time.perf_counter() - t0) * 1e3)

    solver.factorize = timed
    t0 = time.perf_counter()
    tr = sim.rollout(steps, progress=True)
    wall = time.perf_counter() - t0
    d = tr.diagnostics
    iters = int(d["newton_iterations"].sum())
    phases = ("assembly", "factorization", "solve", "contact", "ccd", "line_search", "other")
    split = {p: float(d["time_" + p].sum()) for p in phases}
    per_iter = np.array([d["wall_s"][k] / d["newton_iterations"][k] for k in range(len(d["wall_s"]))]) * 1e3
    com = tr.centre_of_mass(0)
    vz = np.diff(com[:, 2]) / h
    out = dict(
        tets=mdl.num_tets, vertices=mdl.num_vertices, dofs=3 * mdl.num_vertices, steps=steps,
        newton_iterations=iters, wall_s=wall, linear_solver=solver.name,
        factor_reuse_cg=int(mdl.options.factor_reuse_cg), factorizations=len(fact_ms),
        cg_iterations=int(np.nansum(d["cg_iterations"])),
        torch_threads=torch.get_num_threads(),
        factorization_ms_median=float(np.median(fact_ms)),
        per_iteration_ms_median=float(np.median(per_iter)),
        time_split=split,
        time_split_fraction={k: v / max(sum(split.values()), 1e-12) for k, v in split.items()},
        min_distance_m=float(np.nanmin(d["min_distance_m"])),
        min_det_F=float(d["min_det_F"].min()),
        rebound_speed=float(vz.max()),
        impact_speed=float(-vz.min()),
        nan_seen=bool(not np.isfinite(tr.positions).all()),
    )
    out["per_iteration_over_factorization"] = out["per_iteration_ms_median"] / out["factorization_ms_median"]
    # with factor reuse most iterations factorise nothing: the time per iteration against the
    # factorisations the run needed, and the assembly's and line search's share of them
    out["factorizations_per_iteration"] = len(fact_ms) / max(iters, 1)
    out["assembly_over_factorization"] = split["assembly"] / max(split["factorization"], 1e-12)
    out["line_search_over_factorization"] = split["line_search"] / max(split["factorization"], 1e-12)
    # the same per Newton iteration, against one (median) factorisation: what an iteration spends
    # around the solve, whether or not it factorised
    fm = out["factorization_ms_median"]
    for p in ("assembly", "line_search", "solve"):
        out[f"{p}_ms_per_iteration"] = split[p] * 1e3 / max(iters, 1)
        out[f"{p}_per_iteration_over_factorization"] = out[f"{p}_ms_per_iteration"] / fm
    return out
