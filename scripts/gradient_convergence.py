"""Which slope is the physics'? The adjoint and the adaptive objective's secants as the step control tightens.

    RBADV_THREADS=1 python scripts/gradient_convergence.py [--tets 300] [--steps 10] \
        [--factors 1,4,16,64] [--json logs/gradient_convergence.json]     # and .png

The drop of ``scripts/bench_adjoint.py`` (its sphere, loss and random direction d of E, nu, rho,
alpha, seed 0) at step_tol = 4e-3 / factor and Newton tolerance 1e-9 m/s. Per factor: the adjoint's
directional derivative g.d with the schedule held fixed and with the step controller
differentiated (``adjoint_differentiated``), the adaptive forward's secants (R(x + eps d) -
R(x)) / eps at eps 1e-3 and 1e-2 (the schedule free to move, as the optimiser sees it), the secant
with the base schedule replayed at 1e-3, the loss and the number of internal steps. If the
adaptive secants converge onto the adjoint as the tolerance shrinks, their gap at the default
tolerance is the adaptive discretisation's error in the objective's slope, not the adjoint's.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("RBADV_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench_adjoint import final_pose_loss, lumped, sphere_mesh  # noqa: E402

FIELDS = ("E", "nu", "rho", "alpha")


def one_factor(mesh, steps: int, step_tol: float, base, d, a, B, log, kappa="adaptive") -> dict:
    from rbadv.sim.adjoint.rollout import differentiable_rollout
    from rbadv.sim.model import BodySpec, Plane, SimOptions, build_model
    from rbadv.sim.simulator import Material, Simulator

    model = build_model([BodySpec("ball", mesh, velocity=np.array([0.0, 0.0, -5.0]))],
                        planes=[Plane(np.array([0.0, 0.0, 1.0]), np.zeros(3))],
                        options=SimOptions(h=0.01, newton_tol=1e-9, step_tol=step_tol, kappa=kappa))
    rest = torch.from_numpy(model.rest)
    t0 = time.perf_counter()
    adjs = {}
    for mode in ("differentiate", "frozen"):  # the step controller differentiated, the schedule held
        leaves = [getattr(base, k).clone().requires_grad_(True) for k in FIELDS]
        mat = Material(*leaves)
        rec = {}
        qs, _ = differentiable_rollout(model, mat, steps, record=rec, step_control=mode)
        loss = final_pose_loss(qs[-1], rest, lumped(model, mat.rho, mat.alpha), a, B)
        loss.backward()
        adjs[mode] = float(sum((x.grad * di).sum() for x, di in zip(leaves, d)))
    adj = adjs["frozen"]
    f0 = float(loss.detach())

    def loss_at(s, schedule=None):
        m = Material(*(getattr(base, k) + s * di for k, di in zip(FIELDS, d)))
        tr = Simulator(model, m).rollout(steps, schedule=schedule)
        return float(final_pose_loss(torch.from_numpy(tr.positions[-1]), rest, lumped(model, m.rho, m.alpha), a, B))

    out = dict(step_tol=step_tol, loss=f0, adjoint=adj, adjoint_differentiated=adjs["differentiate"],
               internal_steps=sum(len(h) for h in rec["schedule"]), adaptive={}, replayed={})
    for e in (1e-3, 1e-2):
        out["adaptive"][f"{e:g}"] = (loss_at(e) - f0) / e
    out["replayed"][f"{1e-3:g}"] = (loss_at(1e-3, schedule=rec["schedule"]) - f0) / 1e-3
    out["wall_s"] = time.perf_counter() - t0
    log(f"step_tol {step_tol:.3g}: {out['internal_steps']} internal steps, loss {f0:.12g}, adjoint {adj:.6g} "
        f"(controller differentiated {adjs['differentiate']:.6g}), "
        f"adaptive secants {out['adaptive']}, replayed {out['replayed']} ({out['wall_s']:.1f} s)")
    return out


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rbadv.recording.atomic import savefig

    rows = res["runs"]
    tol = [r["step_tol"] for r in rows]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.semilogx(tol, [r["adjoint"] for r in rows], "ko-", label="adjoint g.d (schedule fixed)")
    ax.semilogx(tol, [r["adjoint_differentiated"] for r in rows], "rD-", label="adjoint g.d (controller differentiated)")
    for key, mk in ((f"{1e-3:g}", "s--"), (f"{1e-2:g}", "^--")):
        ax.semilogx(tol, [r["adaptive"][key] for r in rows], mk, label=f"adaptive secant, eps {key}")
    ax.semilogx(tol, [r["replayed"][f"{1e-3:g}"] for r in rows], "x:", label="replayed secant, eps 1e-3")
    ax.invert_xaxis()
    ax.set_xlabel("step_tol (finer to the right)")
    ax.set_ylabel("directional derivative of the loss")
    ax.set_title(f"drop, {res['tets']} tets, {res['steps']} steps of 10 ms, kappa {res['kappa']}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    savefig(fig, path)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tets", type=int, default=300)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--factors", default="1,4,16,64", help="step_tol = 4e-3 / factor")
    ap.add_argument("--kappa", default="adaptive", help='barrier stiffness [J/m^4] or "adaptive"')
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default="logs/gradient_convergence.json")
    args = ap.parse_args(argv)
    from rbadv.runtime.threads import apply_thread_policy
    from rbadv.sim.simulator import Material

    apply_thread_policy()
    torch.set_num_threads(1)
    mesh = sphere_mesh(args.tets)
    mesh = mesh.transformed(translation=[0.0, 0.0, -mesh.vertices[:, 2].min() + 0.02])
    T = mesh.tets.shape[0]
    rng = np.random.default_rng(args.seed)  # the draws of bench_adjoint: a, B, then d
    base = Material.uniform(T, 6.5e10, 0.3, 2500.0, 1.0)
    a = torch.tensor(rng.standard_normal(3))
    B = torch.tensor(rng.standard_normal((3, 3)))
    d = [torch.tensor(rng.standard_normal(T)) * getattr(base, k) for k in FIELDS]
    d[3] = -d[3].abs()  # alpha stays <= 1
    kappa = args.kappa if args.kappa == "adaptive" else float(args.kappa)
    res = dict(tets=T, steps=args.steps, seed=args.seed, newton_tol=1e-9, kappa=kappa, runs=[])
    for f in (float(v) for v in args.factors.split(",")):
        res["runs"].append(one_factor(mesh, args.steps, 4e-3 / f, base, d, a, B, lambda m: print(m, flush=True),
                                      kappa))
    fine = res["runs"][-1]
    for r in res["runs"]:
        r["adjoint_rel_to_finest_adjoint"] = abs(r["adjoint"] - fine["adjoint"]) / abs(fine["adjoint"])
        r["differentiated_rel_to_finest_adjoint"] = abs(r["adjoint_differentiated"] - fine["adjoint"]) / abs(fine["adjoint"])
        r["adaptive_rel_to_adjoint"] = {k: abs(v - r["adjoint"]) / abs(v) for k, v in r["adaptive"].items()}
        r["adaptive_rel_to_finest_adjoint"] = {k: abs(v - fine["adjoint"]) / abs(fine["adjoint"])
                                               for k, v in r["adaptive"].items()}
    from rbadv.bench.harness import write_json_and_png

    write_json_and_png(args.json, res, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
