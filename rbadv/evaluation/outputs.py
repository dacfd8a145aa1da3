"""The evaluation's files: the report as JSON, the trajectories, a figure and the logs.

:func:`write_outputs` writes ``evaluation.json``, ``trajectories.npz``, ``evaluation.png``
(:func:`plot`) and ``evaluation.rrd`` / ``evaluation.mcap`` into a folder, each atomically.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rbadv.evaluation.runs import DemoEvaluation

COLOURS = dict(rigid="tab:blue", stiff="black", adversarial="tab:red", reference="tab:green")


def plot(evaluation: DemoEvaluation, path: str | Path) -> Path:
    """PNG of the centre-of-mass paths overlaid (rigid engines blue, stiff FEM baseline black,
    FEM adversarial red, FEM reference green; rigid adversarial dotted) in a top and a side
    view, and each run's distance from the stiff baseline (else MuJoCo's reference) over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rep = evaluation.report
    mo = evaluation.motions
    style = {
        "mujoco_reference": dict(color=COLOURS["rigid"], ls="-", lw=1.6),
        "pybullet_reference": dict(color=COLOURS["rigid"], ls="--", lw=1.4),
        "mujoco_adversarial": dict(color="tab:cyan", ls=":", lw=1.2),
        "pybullet_adversarial": dict(color="tab:cyan", ls="-.", lw=1.0),
        "fem_stiff": dict(color=COLOURS["stiff"], ls="-", lw=1.6),
        "fem_reference": dict(color=COLOURS["reference"], ls=":", lw=1.4),
        "fem_adversarial": dict(color=COLOURS["adversarial"], ls="-", lw=1.6),
    }
    bodies = sorted({b for m in mo.values() for b in m if b in rep["engine"]["bodies"]})
    allc = np.concatenate([mo[r][b].com for r in mo for b in bodies if b in mo[r]])
    span = np.ptp(allc, axis=0)
    hx = 0 if span[0] >= span[1] else 1
    fig, ax = plt.subplots(1, 3, figsize=(16, 5))
    for r, m in mo.items():
        for i, b in enumerate(bodies):
            if b not in m:
                continue
            c = m[b].com
            kw = dict(style.get(r, {}))
            label = r if i == 0 else None
            ax[0].plot(c[:, 0], c[:, 1], label=label, **kw)
            ax[1].plot(c[:, hx], c[:, 2], label=label, **kw)
    for r, m in evaluation.partial.items():
        for i, b in enumerate(bodies):
            if b not in m:
                continue
            c = m[b].com
            kw = dict(style.get(r, {}), alpha=0.6)
            label = f"{r} (failed at t = {m[b].times[-1]:.3g} s)" if i == 0 else None
            ax[0].plot(c[:, 0], c[:, 1], label=label, **kw)
            ax[1].plot(c[:, hx], c[:, 2], label=label, **kw)
            ax[0].plot(c[-1:, 0], c[-1:, 1], "x", color=kw["color"])
            ax[1].plot(c[-1:, hx], c[-1:, 2], "x", color=kw["color"])
    ax[0].set(xlabel="x [m]", ylabel="y [m]", title="top view (centre of mass)")
    ax[1].set(xlabel=f"{'xy'[hx]} [m]", ylabel="z [m]", title="side view")
    for a in ax[:2]:
        a.set_aspect("equal", adjustable="datalim")
        a.grid(alpha=0.3)
    base = "fem_stiff" if "fem_stiff" in mo else "mujoco_reference"
    body = rep["angle_rule"]["body"]
    t = np.asarray(rep["times"])
    for r, m in mo.items():
        if r == base or body not in m or body not in mo[base]:
            continue
        d = np.linalg.norm(m[body].com - mo[base][body].com, axis=1)
        ax[2].semilogy(t, np.maximum(d, 1e-16), label=r, **style.get(r, {}))
    ax[2].set(xlabel="t [s]", ylabel=f"|com − com({base})| [m]", title=f"{body}: distance from {base}")
    ax[2].grid(alpha=0.3)
    ax[0].legend(fontsize=7, loc="best")
    ax[2].legend(fontsize=7, loc="best")
    fig.suptitle(f"{rep['scene']} demo ({rep['size']}): {rep['material']['description']}", fontsize=9)
    fig.tight_layout()
    from rbadv.recording.atomic import savefig

    path = savefig(fig, Path(path), dpi=110)
    plt.close(fig)
    return path


def write_outputs(evaluation: DemoEvaluation, out_dir: str | Path, *, logs: bool = True, figure: bool = True) -> dict:
    """Write ``evaluation.json``, ``trajectories.npz`` (with each run's ``<run>/energy_J``),
    ``evaluation.png`` and (``logs``) ``evaluation.rrd`` / ``evaluation.mcap`` into ``out_dir``,
    each atomically (``rbadv.recording.atomic``); returns {kind: path} (also stored in the report
    under ``files``). The caller chooses the folder (the command line claims a new one:
    ``rbadv.runtime.run_folder``)."""
    from rbadv.recording.schema import run_metadata, to_jsonable
    from rbadv.recording.atomic import savez, write_json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rep = evaluation.report
    files = {"json": str(out / "evaluation.json"), "trajectories": str(out / "trajectories.npz")}
    arrays = {"times": np.asarray(rep["times"])}
    for r, m in evaluation.motions.items():
        for b, rt in m.items():
            for k in ("com", "quat", "lin_vel", "ang_vel"):
                arrays[f"{r}/{b}/{k}"] = getattr(rt, k)
    for r, e in evaluation.energies.items():
        arrays[f"{r}/energy_J"] = np.asarray(e)
    for r, m in evaluation.partial.items():
        for b, rt in m.items():
            arrays[f"partial/{r}/{b}/times"] = rt.times
            for k in ("com", "quat", "lin_vel", "ang_vel"):
                arrays[f"partial/{r}/{b}/{k}"] = getattr(rt, k)
    savez(files["trajectories"], **arrays)
    if figure:
        files["figure"] = str(plot(evaluation, out / "evaluation.png"))
    if logs:
        from rbadv.recording.mcap_log import write_mcap
        from rbadv.recording.rrd import write_rrd

        rigid = {f"{r}/{b}": rt for r, m in evaluation.motions.items() if not r.startswith("fem_")
                 for b, rt in m.items()}
        meshes = {k: evaluation.surfaces[rt.name] for k, rt in rigid.items() if rt.name in evaluation.surfaces}
        md = run_metadata(scene=rep["scene"], material_file=rep["material"]["path"], size=rep["size"],
                          material=rep["material"]["spec"], command="evaluate")
        files["rrd"] = str(write_rrd(out / "evaluation.rrd", evaluation.fem or None, rigid, rigid_meshes=meshes,
                                     metadata=md))
        files["mcap"] = str(write_mcap(out / "evaluation.mcap", evaluation.fem or None, rigid, rigid_meshes=meshes,
                                       metadata=md))
    rep["files"] = files
    write_json(files["json"], to_jsonable(rep, "report"))  # last: its presence means the folder is complete
    return files
