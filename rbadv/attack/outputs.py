"""What an attack run leaves when it ends (``rbadv.attack.run``): the best and final fields, the
summary, the objective and material figures, the construct logs (.rrd, .mcap) of the reference,
best and final runs, and the scene's evaluation of the best field (``rbadv.evaluation``, with the
robust one for a robust attack)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rbadv.runtime.errors import SimulationError
from rbadv.field.plausibility import field_plausibility, inverted


def finish(cfg, out: Path, env, ev_best, ev_final, history, opt_wall: float, *, evaluate: bool, log) -> dict:
    """Write the run's result files (fields, figures, construct logs, the evaluation) and return
    the summary (``summary.json`` of the module docstring, less ``resumed``)."""
    env.save_field(ev_best.field, out / "best_field.npz")
    env.save_field(ev_final.field, out / "final_field.npz")
    grads = [h for h in history if h["kind"] == "gradient"]
    first = grads[0] if grads else None
    summary = dict(
        scene=env.scene.name, size=cfg.size, tets=env.num_tets, fields=list(env.action_fields),
        objective_kind=env.objective_kind, iterations=cfg.iterations, construct_steps=env.steps,
        optimisation_wall_s=float(sum(h["wall_s"] for h in grads)), session_wall_s=opt_wall,
        seconds_per_iteration=float(np.median([h["wall_s"] for h in grads])) if grads else None,
        initial_objective=first["objective"] if first else None,
        best=dict(objective=ev_best.objective, divergence=ev_best.divergence, target_cost=ev_best.target_cost,
                  max_moment_residual=ev_best.max_moment_residual, rotation_deg=ev_best.rotation_deg,
                  direction_deg=ev_best.direction_deg, rigid=ev_best.rigid),
        final=dict(objective=ev_final.objective, max_moment_residual=ev_final.max_moment_residual,
                   rotation_deg=ev_final.rotation_deg, direction_deg=ev_final.direction_deg),
        out=str(out))
    summary["plausibility"] = dict(field_plausibility(ev_best.field, env.field_bounds),
                                   construct_min_det_F=ev_best.diagnostics.get("min_det_F"))
    _plot_history(history, env, out / "objective.png")
    _plot_field(env, ev_best.field, out / "material.png")
    _write_logs(env, ev_best, ev_final, out)
    summary["evaluation"] = _evaluation(env, out / "best_field.npz", out, log) if evaluate else None
    dets = (summary["evaluation"] or {}).get("fem_min_det_F")
    if dets:  # the demo's smallest det F per FEM run; <= 0: a tet turned inside out
        summary["plausibility"]["demo_min_det_F"] = dets
        summary["plausibility"]["demo_adversarial_inverted"] = inverted(dets.get("fem_adversarial"))
    return summary


def _evaluation(env, field_path: Path, out: Path, log):
    """Run the scene's evaluation (``rbadv.evaluation``: the demo in MuJoCo, PyBullet and the FEM)
    on the best field; returns a compact summary (the full report is in
    ``out/evaluation/evaluation.json``) or None when it failed."""
    from rbadv.evaluation import evaluate, format_table, write_outputs

    try:
        ev = evaluate(env.scene if getattr(env, "scene_override", False) else env.scene_arg, str(field_path),
                      size=env.size)
    except (SimulationError, ValueError) as e:  # the attack's result stays; the failure is reported
        log(f"evaluation failed: {e}")
        return dict(error=str(e))
    if env.robust:
        from rbadv.evaluation.robust import robust_evaluation

        try:  # held-out throws: seed + 1 draws other perturbations than the K starts it was trained on
            ev.report["robust"] = robust_evaluation(env.scene, str(field_path), size=env.size, k=env.robust,
                                                    seed=env.robust_seed + 1, calibration=ev.report["calibration"],
                                                    log=log)
        except (SimulationError, ValueError) as e:
            log(f"robust evaluation failed: {e}")
            ev.report["robust"] = dict(error=str(e))
    files = write_outputs(ev, out / "evaluation")
    log(format_table(ev.report))
    rep = ev.report
    keys = ("rigid_reference_vs_adversarial_max_m", "angle_rule", "angles_deg", "angles_after_impact_deg",
            "outcomes_agree", "unphysical_runs", "warnings")
    summary = {k: rep.get(k) for k in keys}
    summary["outcomes"] = {name: (r.get("outcome") or {}).get("label", r.get("status"))
                           for name, r in rep.get("runs", {}).items()}
    summary["fem_min_det_F"] = {name: r.get("min_det_F") for name, r in rep.get("runs", {}).items()
                                if name.startswith("fem_") and r.get("min_det_F") is not None}
    summary["files"] = files
    if "robust" in rep:
        summary["robust"] = {k: v for k, v in rep["robust"].items() if k not in ("throws",)}
        if isinstance(summary["robust"].get("fine_tolerance_outcome"), dict):
            summary["robust"]["fine_tolerance_outcome"] = {k: v for k, v in summary["robust"]["fine_tolerance_outcome"].items()
                                                           if k != "runs"}
    return summary


def _write_logs(env, ev_best, ev_final, out: Path) -> None:
    import torch

    from rbadv.attack.problem import FIELDS
    from rbadv.recording.schema import run_metadata
    from rbadv.recording.mcap_log import write_mcap
    from rbadv.recording.rrd import write_rrd

    # robust attacks log the first perturbed start (its reference, best and final runs)
    ref = env.starts[0].reference() if env.starts else env.reference()
    fem = {"reference": ref, "best": ev_best.trajectory, "final": ev_final.trajectory}
    colors = {}
    for key, fld in (("reference", env.reference_field), ("best", ev_best.field), ("final", ev_final.field)):
        mat = env.material({k: torch.from_numpy(getattr(fld, k)) for k in FIELDS})
        colors[key] = np.log10(mat.E.numpy())
    meta = run_metadata(scene=env.scene.name, material_file=out / "best_field.npz", stage="construct",
                        size=env.size, keys="reference, best, final")
    write_rrd(out / "construct.rrd", fem, None, material_colors=colors, metadata=meta)
    write_mcap(out / "construct.mcap", fem, None, material_colors=colors, metadata=meta)


def _plot_history(history: list, env, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = [r for r in history if r["kind"] in ("gradient", "final")]
    it = [r["iteration"] for r in h]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot(it, [r["objective"] for r in h], "o-")
    ax[0].set_xlabel("iteration")
    ax[0].set_ylabel({"divergence": "divergence [m^2]", "direction": "1 - cos(direction change)",
                      "target_x": "-(x - target)^2 [m^2]"}.get(
        env.objective_kind, "-tau^2 |v - target|^2 [m^2]"))
    ax[0].set_title(f"{env.scene.name} ({env.size}): objective")
    res = [max(r["max_moment_residual"], 1e-18) for r in h]
    ax[1].semilogy(it, res, "o-", color="C1")
    ax[1].set_xlabel("iteration")
    ax[1].set_ylabel("max |m - m_ref| / scale")
    ax[1].set_title("moment residual")
    fig.tight_layout()
    from rbadv.recording.atomic import savefig

    savefig(fig, path, dpi=90)
    plt.close(fig)


def _plot_field(env, fld, path: Path) -> None:
    """Mid-slices of each field (tets whose centroid lies in the middle fifth along the mesh's
    thinnest axis; every tet for a plate-like mesh), in the template mesh's frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mesh = env.mesh
    c = mesh.vertices[mesh.tets].mean(1)
    ext = mesh.vertices.max(0) - mesh.vertices.min(0)
    ax_n = int(np.argmin(ext))
    mid = 0.5 * (mesh.vertices[:, ax_n].max() + mesh.vertices[:, ax_n].min())
    if ext[ax_n] < 0.5 * np.sort(ext)[1]:  # a plate (the star): every tet, seen through the plate
        sel = np.ones(len(c), bool)
    else:
        sel = np.abs(c[:, ax_n] - mid) <= 0.1 * ext[ax_n]
        if sel.sum() < 10:
            sel = np.ones(len(c), bool)
    u, v = [i for i in range(3) if i != ax_n]
    names = env.field_bounds.field_names
    fig, axes = plt.subplots(1, len(names), figsize=(3.6 * len(names), 3.4))
    labels = dict(E="log10 E [Pa]", nu="nu [-]", rho="rho [kg/m^3]", alpha="alpha [-]",
                  viscosity="log10 viscosity [Pa s]")
    for a, name in zip(np.atleast_1d(axes), names):
        lo, hi = env.field_bounds.range(name)
        logs = name == "E" or (name == "viscosity" and lo > 0)
        val = np.log10(getattr(fld, name)) if logs else getattr(fld, name)
        if logs:
            lo, hi = np.log10(lo), np.log10(hi)
        elif name == "viscosity":
            labels[name] = "viscosity [Pa s]"
        sc = a.scatter(c[sel, u], c[sel, v], c=val[sel], s=8, cmap="viridis", vmin=lo, vmax=hi)
        a.set_aspect("equal")
        a.set_title(labels[name])
        a.set_xlabel("xyz"[u] + " [m]")
        a.set_ylabel("xyz"[v] + " [m]")
        fig.colorbar(sc, ax=a, shrink=0.8)
    where = (f"all {len(c)} tets, seen along {'xyz'[ax_n]}" if sel.all() else
             f"mid-slice {'xyz'[ax_n]} = {mid:.3g} m, {int(sel.sum())} tets")
    fig.suptitle(f"{env.scene.name}: material field ({where})")
    fig.tight_layout()
    from rbadv.recording.atomic import savefig

    savefig(fig, path, dpi=90)
    plt.close(fig)
