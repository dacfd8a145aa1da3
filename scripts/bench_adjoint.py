"""Benchmark the adjoint: the 9k-tet sphere drop, gradients of a final-pose loss w.r.t. E, nu, rho, alpha.

    python scripts/bench_adjoint.py [--tets 9000] [--steps 25] [--json PATH] [--no-fd] [--checkpoint]
                                    [--compare-checkpoint] [--newton-tol TOL] [--fd-newton-tol TOL]
                                    [--torch-threads N] [--repeats N]

Scene (as scripts/bench_sim.py): sphere r = 0.121 m, E = 6.5e10 Pa, nu = 0.3, rho = 2500 kg/m^3,
lowest point 2 cm above the plane z = 0, moving down at 5 m/s, h = 0.01 s, BDF-2, adaptive
barrier stiffness. Loss: a fixed random linear function of the final centre of mass [m] and
of the final orientation (rotation matrix of the polar decomposition, DESIGN §7).
Timed: the differentiable forward (``differentiable_rollout``, which also copies each
step's factor) and ``loss.backward()``. Gradient checks, along one random direction d of all four fields (relative steps 1e-4; one-sided,
second order, as alpha = 1 is its upper bound), against the adjoint's directional derivative:
``fd_replayed_rel_error`` replays the base run's internal step schedule (what the adjoint holds
fixed: the adjoint's own correctness) at ``--fd-newton-tol`` (1e-9 m/s: at the default tolerance
the impact steps keep residual forces and FD is noise), ``fd_replayed_rel_error_at_newton_tol``
the same at the timed run's tolerance; ``fd_check_rel_error`` re-runs the adaptive forward, whose
schedule moves with the material; ``fd_adaptive.<eps>`` are the adaptive objective's secant
slopes at relative steps 1e-4 .. 1e-1 (the optimiser's scale) against the adjoint's. Memory: peak RSS, and the resident-set growth over the
first forward (what the tape holds: states, per-step factors). ``--compare-checkpoint`` reruns
forward + backward in checkpoint mode in a child process and adds its figures under
"checkpoint_mode". The machines are shared and noisy: the load average is recorded.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from rbadv.mesh.tetmesh import TetMesh
from rbadv.sim.adjoint.rollout import differentiable_rollout
from rbadv.sim.model import BodySpec, Plane, SimOptions, build_model
from rbadv.sim.simulator import Material, Simulator

RADIUS = 0.121


def sphere_mesh(target_tets: int) -> TetMesh:
    """The sphere generator's ball (``rbadv.mesh.generators.sphere``) of about ``target_tets`` tets."""
    from rbadv.mesh.generators.sphere import sphere

    return sphere(RADIUS, target_tets)


def polar_rotation(A: torch.Tensor, iterations: int = 30) -> torch.Tensor:
    """Rotation factor of A (3, 3) by the scaled Newton iteration R <- (R + R^-T) / 2
    (differentiable, unlike an SVD with repeated singular values: a ball's A is ~ s R)."""
    R = A / torch.linalg.matrix_norm(A) * np.sqrt(3.0)
    for _ in range(iterations):
        R = 0.5 * (R + torch.linalg.inv(R).transpose(0, 1))
    return R


def final_pose_loss(q: torch.Tensor, rest: torch.Tensor, masses: torch.Tensor, a: torch.Tensor,
                    B: torch.Tensor) -> torch.Tensor:
    """a . c + sum(B * R): c the centre of mass [m] of q (N, 3), R the best-fit rotation to rest."""
    m = masses / masses.sum()
    c = (m[:, None] * q).sum(0)
    C = (m[:, None] * rest).sum(0)
    R = polar_rotation(((q - c) * m[:, None]).T @ (rest - C))
    return (a * c).sum() + (B * R).sum()


def lumped(model, rho, alpha):
    w = rho * alpha * model.volumes
    out = torch.zeros(model.num_vertices, dtype=torch.float64)
    return out.index_add(0, model.tets_t.reshape(-1), (w / 4.0).repeat_interleave(4))


def current_rss_mb() -> float:
    """Resident set size now [MB] (Linux /proc)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tets", type=int, default=9000)
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--no-fd", action="store_true", help="skip the finite-difference check (2 more rollouts)")
    ap.add_argument("--checkpoint", action="store_true", help="checkpoint mode (keep only states)")
    ap.add_argument("--compare-checkpoint", action="store_true", help="also run checkpoint mode in a child process")
    ap.add_argument("--newton-tol", type=float, default=SimOptions().newton_tol, help="[m/s], timed run")
    ap.add_argument("--fd-newton-tol", type=float, default=1e-9,
                    help="[m/s] for the FD check (the default tolerance leaves ~0.5 N residual forces after"
                         " impact: FD noise would swamp the check); the adjoint is rerun at this tolerance")
    ap.add_argument("--kappa", default="adaptive",
                    help='barrier stiffness [J/m^4] or "adaptive" (the adaptive policy reads the masses, which the'
                         ' adjoint holds fixed: a fixed value removes that term from the replayed check)')
    ap.add_argument("--step-control", default="frozen", choices=("frozen", "differentiate"),
                    help="the adjoint's step sizes: held (its replayed check is fd_replayed_rel_error) or the step"
                         " controller differentiated (its check is fd_check_rel_error, the adaptive re-run)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=1, help="back-to-back forward+backward runs (medians)")
    ap.add_argument("--torch-threads", type=int, default=None,
                    help="torch intra-op threads (default: torch's choice); on a shared, loaded machine 1 thread ran"
                         " the torch parts of forward and backward several times faster than 2")
    args = ap.parse_args(argv)
    if args.torch_threads is not None:
        torch.set_num_threads(args.torch_threads)

    # warm-up: torch imports sympy on the first autograd.grad with grad_outputs (~0.5 s, once per process)
    x = torch.ones(3, dtype=torch.float64, requires_grad=True)
    torch.autograd.grad(2.0 * x, [x], grad_outputs=torch.ones(3, dtype=torch.float64))
    mesh = sphere_mesh(args.tets)
    mesh = mesh.transformed(translation=[0.0, 0.0, -mesh.vertices[:, 2].min() + 0.02])

    kappa = args.kappa if args.kappa == "adaptive" else float(args.kappa)

    def make_model(tol):
        return build_model([BodySpec("ball", mesh, velocity=np.array([0.0, 0.0, -5.0]))],
                           planes=[Plane(np.array([0.0, 0.0, 1.0]), np.zeros(3))],
                           options=SimOptions(h=0.01, newton_tol=tol, kappa=kappa))

    model = make_model(args.newton_tol)
    T = model.num_tets
    rng = np.random.default_rng(args.seed)
    base = Material.uniform(T, 6.5e10, 0.3, 2500.0, 1.0)
    a = torch.tensor(rng.standard_normal(3))
    B = torch.tensor(rng.standard_normal((3, 3)))
    rest = torch.from_numpy(model.rest)
    print(f"sphere: {mesh.num_vertices} vertices, {T} tets; {args.steps} steps; checkpoint={args.checkpoint}",
          flush=True)

    runs = []
    for _ in range(args.repeats):  # back-to-back runs; medians reported (the machines are noisy)
        leaves = [getattr(base, k).clone().requires_grad_(True) for k in ("E", "nu", "rho", "alpha")]
        mat = Material(*leaves)
        rec = {}
        load0 = os.getloadavg()[0]
        rss0 = current_rss_mb()
        t0 = time.perf_counter()
        qs, vs = differentiable_rollout(model, mat, args.steps, checkpoint=args.checkpoint, record=rec,
                                        step_control=args.step_control)
        loss = final_pose_loss(qs[-1], rest, lumped(model, mat.rho, mat.alpha), a, B)
        t1 = time.perf_counter()
        if not runs:  # the tape's memory: resident-set growth over the first forward
            tape_mb = current_rss_mb() - rss0
        loss.backward()
        t2 = time.perf_counter()
        runs.append((t1 - t0, t2 - t1))
        del qs, vs
    forward_s = float(np.median([f for f, _ in runs]))
    backward_s = float(np.median([b for _, b in runs]))
    ratio = float(np.median([b / f for f, b in runs]))
    grads = [x.grad.detach().clone() for x in leaves]
    grad_norm = float(torch.sqrt(sum((g**2).sum() for g in grads)))
    bwd = rec["backward"]
    out = dict(
        tets=T, vertices=mesh.num_vertices, steps=args.steps, checkpoint=args.checkpoint, newton_tol=args.newton_tol,
        kappa=kappa, step_control=args.step_control,
        forward_s=forward_s, backward_s=backward_s, backward_over_forward=ratio,
        runs_forward_backward_s=runs,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, loss=float(loss.detach()),
        grad_norm=grad_norm, rss_growth_over_forward_mb=tape_mb, load_average_1min=[load0, os.getloadavg()[0]],
        grad_norms={k: float(g.norm()) for k, g in zip(("E", "nu", "rho", "alpha"), grads)},
        newton_iterations=[s["newton_iterations"] for s in rec["forward"]],
        cg_iterations=[s["cg_iterations"] for s in bwd][::-1],
        projected_rel_residual=[float(s["projected_rel_residual"]) for s in bwd][::-1],
        forward_residual_N=[s["residual_N"] for s in bwd][::-1],
        backward_step_s=[s["wall_s"] for s in bwd][::-1],
        backward_refactor_s=float(sum(s["refactor_s"] for s in bwd)),
        kappa_held_constant=True, torch_threads=torch.get_num_threads(), machine=platform.machine(), python=platform.python_version(),
    )
    print(f"forward {forward_s:.2f} s, backward {backward_s:.3f} s, ratio {ratio:.4f} (medians of {len(runs)}), "
          f"peak RSS {out['peak_rss_mb']:.0f} MB (+{tape_mb:.0f} MB over the first forward), |grad| {grad_norm:.4g}",
          flush=True)
    print(f"CG iterations per step {out['cg_iterations']}", flush=True)

    if not args.no_fd:
        d = [torch.tensor(rng.standard_normal(T)) * getattr(base, k) for k in ("E", "nu", "rho", "alpha")]
        d[3] = -d[3].abs()  # alpha stays <= 1
        adj = float(sum((g * di).sum() for g, di in zip(grads, d)))
        fmodel = model
        adj_fd = adj
        if args.fd_newton_tol != args.newton_tol:
            fmodel = make_model(args.fd_newton_tol)
            fl = [getattr(base, k).clone().requires_grad_(True) for k in ("E", "nu", "rho", "alpha")]
            fm = Material(*fl)
            frec = {}
            qf, _ = differentiable_rollout(fmodel, fm, args.steps, record=frec, step_control=args.step_control)
            loss_fd0 = final_pose_loss(qf[-1], rest, lumped(fmodel, fm.rho, fm.alpha), a, B)
            loss_fd0.backward()
            loss_fd0 = loss_fd0.detach()
            adj_fd = float(sum((x.grad * di).sum() for x, di in zip(fl, d)))
            fd_schedule = frec["schedule"]
        else:
            loss_fd0 = loss.detach()
            fd_schedule = rec["schedule"]
        eps = 1e-4

        def loss_at(s, mdl=fmodel, schedule=None):
            m = Material(*(getattr(base, k) + s * di for k, di in zip(("E", "nu", "rho", "alpha"), d)))
            tr = Simulator(mdl, m).rollout(args.steps, schedule=schedule)
            qf = torch.from_numpy(tr.positions[-1])
            return float(final_pose_loss(qf, rest, lumped(mdl, m.rho, m.alpha), a, B))

        def one_sided(f0, f):  # alpha = 1 is the upper bound: second order along d (alpha part <= 0)
            return (-3.0 * f0 + 4.0 * f(eps) - f(2.0 * eps)) / (2.0 * eps)

        # (1) the adaptive forward re-run: its step schedule moves with the material
        fd = one_sided(float(loss_fd0), loss_at)
        # (2) the adjoint's own correctness: the base run's schedule replayed (what the adjoint holds fixed)
        fd_rep = one_sided(float(loss_fd0), lambda s: loss_at(s, schedule=fd_schedule))
        fd_rep_prod = one_sided(float(loss.detach()), lambda s: loss_at(s, mdl=model, schedule=rec["schedule"]))
        # (3) the adaptive objective's secant slopes at the optimiser's step sizes (relative steps of d)
        secants = {}
        for e in (1e-4, 1e-3, 1e-2, 1e-1):
            sec = (loss_at(e, mdl=model) - float(loss.detach())) / e
            secants[f"{e:g}"] = dict(secant=sec, rel_error=abs(sec - adj) / abs(sec))
        out.update(fd_check_rel_error=abs(fd - adj_fd) / abs(fd), fd_directional=fd, adjoint_directional=adj_fd,
                   fd_replayed_rel_error=abs(fd_rep - adj_fd) / abs(fd_rep), fd_replayed_directional=fd_rep,
                   fd_replayed_rel_error_at_newton_tol=abs(fd_rep_prod - adj) / abs(fd_rep_prod),
                   fd_adaptive=secants,
                   fd_eps=eps, fd_newton_tol=args.fd_newton_tol, adjoint_directional_at_newton_tol=adj,
                   adjoint_rel_change_from_tolerance=abs(adj - adj_fd) / abs(adj_fd))
        print(f"FD check (newton_tol {args.fd_newton_tol:g}): adjoint {adj_fd:.10g}, FD {fd:.10g} (adaptive re-run:"
              f" relative error {out['fd_check_rel_error']:.3g}), replayed {fd_rep:.10g} (relative error"
              f" {out['fd_replayed_rel_error']:.3g}); at newton_tol {args.newton_tol:g}: adjoint {adj:.10g}, replayed"
              f" FD relative error {out['fd_replayed_rel_error_at_newton_tol']:.3g}", flush=True)
        print("adaptive secants vs the adjoint: " + ", ".join(f"{k}: {v['rel_error']:.3g}" for k, v in secants.items()),
              flush=True)

    if args.compare_checkpoint and not args.checkpoint:
        with tempfile.TemporaryDirectory() as tmp:
            p = Path(tmp) / "ckpt.json"
            cmd = [sys.executable, __file__, "--tets", str(args.tets), "--steps", str(args.steps), "--checkpoint",
                   "--no-fd", "--json", str(p), "--newton-tol", repr(args.newton_tol), "--seed", str(args.seed),
                   "--repeats", str(args.repeats)]
            if args.torch_threads is not None:
                cmd += ["--torch-threads", str(args.torch_threads)]
            subprocess.run(cmd, check=True)
            ck = json.loads(p.read_text())
        keys = ("forward_s", "backward_s", "backward_over_forward", "peak_rss_mb", "rss_growth_over_forward_mb",
                "grad_norm", "backward_refactor_s", "cg_iterations", "load_average_1min")
        out["checkpoint_mode"] = {k: ck[k] for k in keys}
        print(f"checkpoint mode: forward {ck['forward_s']:.2f} s, backward {ck['backward_s']:.3f} s, "
              f"peak RSS {ck['peak_rss_mb']:.0f} MB", flush=True)
    if args.json is not None:
        from rbadv.recording.atomic import write_json

        write_json(args.json, out, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
