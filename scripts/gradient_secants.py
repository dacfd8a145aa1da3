"""Does the adjoint follow the adaptive objective? Its directional derivatives against secants.

    RBADV_THREADS=1 python scripts/gradient_secants.py --scenes ball,star,bunny --size small \
        --directions 10 --eps 1e-4,1e-3,1e-2,1e-1 [--replay] --json logs/gradient_secants.json  # and .png

For each scene, at the attack's starting point (the noisy reference, seed 0), one adjoint gradient
g per ``--step-control`` mode (the step controller differentiated, the schedule held) and, along ``--directions`` random directions d (max norm 1, kept inside the box), the secants
(R(x + eps d) - R(x)) / eps of the reward R with the adaptive forward (its step schedule free to
move with the material, as the optimiser sees it). Reported per scene and eps: the relative error
|g.d - secant| / |secant| per direction, the cosine between the vectors (g.d)_k and (secant)_k
over the directions, and the sign agreements (issue 33, item 4's table). ``--replay`` adds the
same secants with the base run's internal step schedule replayed (the function the adjoint is the
derivative of: its own correctness at the scene's Newton tolerance), under ``replayed.<eps>``;
a replayed step whose Newton fails is counted in ``failures`` and left out. Per scene the
issue's item-3 keys: ``fd_adaptive.<eps>`` and ``fd_replayed.<eps>`` (median relative errors).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("RBADV_THREADS", "1")

import numpy as np  # noqa: E402


def summarise(a: np.ndarray, s: np.ndarray) -> dict:
    """Agreement of the adjoint's directional derivatives a with secants s (NaN: a failed run)."""
    ok = np.isfinite(s)
    a, s = a[ok], s[ok]
    rel = np.abs(a - s) / np.abs(s)
    return dict(secant=s.tolist(), rel_error=rel.tolist(), directions_used=np.flatnonzero(ok).tolist(),
                runs=int(ok.sum()), failures=int((~ok).sum()),
                median_rel_error=float(np.median(rel)) if len(s) else None,
                within_5_percent=int((np.abs(a - s) <= 0.05 * np.abs(s)).sum()),
                cosine=float(a @ s / (np.linalg.norm(a) * np.linalg.norm(s))) if len(s) else None,
                signs_agree=int((np.sign(a) == np.sign(s)).sum()))


def study(scene: str, size: str, directions: int, eps_list, seed: int, log, replay: bool = False,
          accuracy: str = "default", modes=("differentiate", "frozen")) -> dict:
    from rbadv.attack.config import AttackConfig
    from rbadv.attack.run import initial_field, make_problem

    cfg = AttackConfig(scene=scene, size=size, seed=seed, accuracy=accuracy)
    p = make_problem(cfg)
    x = initial_field(p, cfg)
    t0 = time.perf_counter()
    grads = {}
    for mode in modes:  # the adjoint with the step controller differentiated, and with the schedule held
        p.step_control = mode
        for q in p.starts:
            q.step_control = mode
        ev = p.evaluate(x, gradients=True)
        grads[mode] = ev.gradient
        log(f"{scene}: {mode} gradient: forward {ev.timings['forward_s']:.1f} s, backward {ev.timings['backward_s']:.1f} s")
    rng = np.random.default_rng(seed + 100)
    adj = {m: [] for m in modes}
    ds = []
    sec = {f"{e:g}": [] for e in eps_list}
    rep = {f"{e:g}": [] for e in eps_list}
    for k in range(directions):
        d = rng.standard_normal(x.shape)
        d /= np.abs(d).max()
        d[np.abs(x + max(eps_list) * d) > 1.0] = 0.0  # stay inside the box
        ds.append(d)
        for m in modes:
            adj[m].append(float((grads[m] * d).sum()))
        for e in eps_list:
            sec[f"{e:g}"].append((p.evaluate(x + e * d).reward - ev.reward) / e)
            if replay:
                try:
                    rep[f"{e:g}"].append((p.evaluate(x + e * d, schedule=ev.schedule).reward - ev.reward) / e)
                except Exception as exc:  # a replayed step's Newton may fail far from the base
                    log(f"{scene}: replayed eps {e:g} failed: {str(exc).splitlines()[0][:160]}")
                    rep[f"{e:g}"].append(float("nan"))
        log(f"{scene}: direction {k + 1}/{directions}: adjoint " + ", ".join(f"{m} {adj[m][-1]:.6g}" for m in modes)
            + ", secants "
            + ", ".join(f"{key}: {v[-1]:.6g}" for key, v in sec.items())
            + ("; replayed " + ", ".join(f"{key}: {v[-1]:.6g}" for key, v in rep.items()) if replay else ""))
    a = np.array(adj[modes[0]])
    out = dict(reward=ev.reward, tets=p.num_tets, steps=p.steps, step_control=modes[0], adjoint=adj[modes[0]],
               internal_steps=sum(len(h) for h in ev.schedule), wall_s=time.perf_counter() - t0)
    for key in sec:
        out[key] = summarise(a, np.array(sec[key]))
    out["fd_adaptive"] = {key: out[key]["median_rel_error"] for key in sec}
    if replay:
        out["replayed"] = {key: summarise(a, np.array(rep[key])) for key in rep}
        out["fd_replayed"] = {key: out["replayed"][key]["median_rel_error"] for key in rep}
    out["modes"] = {m: dict(adjoint=adj[m], **{key: summarise(np.array(adj[m]), np.array(sec[key])) for key in sec})
                    for m in modes}
    return out


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rbadv.recording.atomic import savefig

    scenes = list(res["scenes"])
    rows = 2 if any("replayed" in r for r in res["scenes"].values()) else 1
    fig, axes = plt.subplots(rows, len(scenes), figsize=(4 * len(scenes), 3.6 * rows), squeeze=False)
    for j, sc in enumerate(scenes):
        r = res["scenes"][sc]
        a = np.array(r["adjoint"])
        for row, (what, parts) in enumerate((("adaptive", r), ("replayed", r.get("replayed")))[:rows]):
            ax = axes[row][j]
            if parts is None:
                ax.axis("off")
                continue
            vals = [a]
            for key in res["eps"]:
                s = np.array(parts[key]["secant"])
                if len(s):
                    ax.scatter(a[parts[key]["directions_used"]], s, s=14,
                               label=f"eps {key}: cos {parts[key]['cosine']:.3f}")
                    vals.append(s)
            lim = np.abs(np.concatenate(vals)).max() * 1.1
            ax.plot([-lim, lim], [-lim, lim], "k--", lw=0.8)
            ax.set_xlabel("adjoint g . d")
            ax.set_ylabel(f"secant of the reward, schedule {what}")
            ax.set_title(f"{sc} ({r['tets']} tets)")
            ax.legend(fontsize=7)
    fig.tight_layout()
    savefig(fig, path)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="ball,star,bunny")
    ap.add_argument("--size", default="small")
    ap.add_argument("--directions", type=int, default=10)
    ap.add_argument("--eps", default="1e-4,1e-3,1e-2,1e-1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--accuracy", default="default", help="the step and Newton tolerances' preset (draft, default, fine)")
    ap.add_argument("--replay", action="store_true", help="also the secants with the base schedule replayed")
    ap.add_argument("--step-control", default="differentiate,frozen",
                    help="the adjoints to compare (the first is plotted and summarised at the top level)")
    ap.add_argument("--json", default="logs/gradient_secants.json")
    a = ap.parse_args(argv)
    from rbadv.runtime.threads import apply_thread_policy

    apply_thread_policy()
    eps = [float(e) for e in a.eps.split(",")]
    res = dict(size=a.size, accuracy=a.accuracy, directions=a.directions, eps=[f"{e:g}" for e in eps], seed=a.seed,
               scenes={})
    for sc in a.scenes.split(","):
        res["scenes"][sc] = study(sc, a.size, a.directions, eps, a.seed, lambda m: print(m, flush=True),
                                  replay=a.replay, accuracy=a.accuracy, modes=tuple(a.step_control.split(",")))
        r = res["scenes"][sc]
        print(f"{sc}: " + "; ".join(f"eps {k}: cosine {r[k]['cosine']:.4f}, median rel. error "
                                    f"{r[k]['median_rel_error']:.3g}, within 5 %: {r[k]['within_5_percent']}/"
                                    f"{a.directions}, signs {r[k]['signs_agree']}/{a.directions}" for k in res["eps"])
              + ("; replayed median rel. errors " + ", ".join(f"{k}: {v:.3g}" for k, v in r["fd_replayed"].items()
                                                              if v is not None) if a.replay else ""),
              flush=True)
        for m, mr in r["modes"].items():
            print(f"{sc}, {m}: " + "; ".join(f"eps {k}: cosine {mr[k]['cosine']:.4f}, median {mr[k]['median_rel_error']:.3g},"
                                            f" within 5 % {mr[k]['within_5_percent']}/{a.directions}" for k in res["eps"]),
                  flush=True)
    from rbadv.bench.harness import write_json_and_png

    write_json_and_png(a.json, res, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
