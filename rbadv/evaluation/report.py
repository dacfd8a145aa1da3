"""The evaluation's report: the runs compared (rigid reference vs adversarial, directions after
the impact), the JSON-ready dict and its plain-text table."""
from __future__ import annotations

import dataclasses

import numpy as np

from rbadv.evaluation.calibration import params_from_dict
from rbadv.evaluation.measures import angle_rule, direction_after, first_impact_end, max_deviation
from rbadv.evaluation.runs import RUN_NAMES, DemoStage, Runs, simulate_rigid, _unphysical_warning
from rbadv.rigid.energy import ENERGY_GAIN_TOL
from rbadv.rigid.engines import ENGINE_NAMES
from rbadv.rigid.from_scene import INPUT_DIGITS

ANGLE_PAIRS = (
    ("fem_stiff", "mujoco_reference"),
    ("fem_stiff", "pybullet_reference"),
    ("mujoco_reference", "pybullet_reference"),
    ("fem_reference", "fem_stiff"),
    ("fem_adversarial", "fem_reference"),
    ("fem_adversarial", "fem_stiff"),
    ("mujoco_adversarial", "mujoco_reference"),
    ("pybullet_adversarial", "pybullet_reference"),
)
"""pairs (a, b) whose directions of motion after the impact are compared; key ``a_vs_b``"""

ROUND_OFF = 1e-15
"""relative mass change of the round-off sensitivity run (``rigid_round_off_sensitivity_m``)"""


# ------------------------------------------------------------------------------------------ comparisons
def rigid_deviations(demo: DemoStage, runs: Runs, calib: dict, fld) -> dict:
    """Per engine, the largest distance between its reference and adversarial runs (surface points
    and com [m]), the same with every bit of the moments given to the engine (no rounding of its
    inputs), and the engine's own sensitivity: reference vs every mass × (1 + :data:`ROUND_OFF`)."""
    bodies = demo.rigid["reference"].bodies
    bumped = dataclasses.replace(demo.rigid["reference"],
                                 bodies=[dataclasses.replace(b, mass=b.mass * (1.0 + ROUND_OFF)) for b in bodies])
    dev, dev_com, sens, dev_raw = {}, {}, {}, {}
    for engine in ENGINE_NAMES:
        params = params_from_dict(engine, calib[engine]["params"])
        ref = runs.motions[f"{engine}_reference"]
        dev[engine], dev_com[engine] = max_deviation(ref, runs.motions[f"{engine}_adversarial"], bodies)
        out, _ = simulate_rigid(engine, bumped, params)
        sens[engine] = max_deviation(ref, out, bodies)[0]
        raw = [simulate_rigid(engine, demo.rigid_scene(w, f, input_digits=None), params)[0]
               for w, f in (("reference", None), ("adversarial", fld))]
        dev_raw[engine] = max_deviation(raw[0], raw[1], bodies)[0]
    return dict(rigid_reference_vs_adversarial_max_m=dev, rigid_reference_vs_adversarial_com_max_m=dev_com,
                rigid_round_off_sensitivity_m=sens, rigid_input_digits=INPUT_DIGITS,
                rigid_reference_vs_adversarial_unrounded_max_m=dev_raw)


def direction_angles(scene, motions: dict, gravity) -> dict:
    """The scene's direction rule applied to every run, and the angles [deg] and largest com
    distances [m] of the :data:`ANGLE_PAIRS`, from the rule's time and from the end of the first
    impact (in fem_stiff, else mujoco_reference)."""
    from rbadv.scene.outcome import angle_between_deg

    body, after = angle_rule(scene)
    base = "fem_stiff" if "fem_stiff" in motions else "mujoco_reference"
    t_imp = first_impact_end(motions[base][body], gravity)
    rule_after = after if after is not None else (t_imp or 0.0)
    directions, dirs_imp = {}, {}
    for name, mo in motions.items():
        if body in mo:
            directions[name] = direction_after(mo[body], rule_after)
            dirs_imp[name] = direction_after(mo[body], t_imp or 0.0)
    angles, angles_imp, dist = {}, {}, {}
    for a, b in ANGLE_PAIRS:
        if a in directions and b in directions:
            k = f"{a}_vs_{b}"
            angles[k] = angle_between_deg(directions[a], directions[b])
            angles_imp[k] = angle_between_deg(dirs_imp[a], dirs_imp[b])
            dist[k] = max(float(np.linalg.norm(motions[a][n].com - motions[b][n].com, axis=-1).max())
                          for n in motions[a] if n in motions[b])
    return dict(angle_rule=dict(body=body, after_s=rule_after, from_scene_rule=after is not None),
                directions={n: d.tolist() for n, d in directions.items()}, angles_deg=angles, impact_end_s=t_imp,
                angles_after_impact_deg=angles_imp, max_com_distance_m=dist)


# ------------------------------------------------------------------------------------------ the report
def build_report(scene, size: str, mat, calib: dict, demo: DemoStage, runs: Runs) -> dict:
    """The JSON-ready report (its keys: :func:`rbadv.evaluation.evaluate`)."""
    entries = runs.entries
    rs = demo.rigid["reference"]
    times = demo.times
    labels = {n: r["outcome"]["label"] for n, r in entries.items() if r.get("outcome")}
    trio = [n for n in ("fem_stiff", "mujoco_reference", "pybullet_reference") if n in labels]
    deviations = rigid_deviations(demo, runs, calib, mat.field)
    angles = direction_angles(scene, runs.motions, demo.gravity)
    return dict(
        scene=scene.name,
        scene_path=str(scene.path),
        size=size,
        stage="demo",
        material=dict(spec=mat.spec, description=mat.description, path=mat.path,
                      max_relative_moment_error=mat.max_relative_moment_error,
                      moments_reference=mat.moments_reference.tolist(), moments_field=mat.moments_field.tolist()),
        h_s=float(scene.demo.h),
        inversion_barrier=float(scene.demo.inversion_barrier if scene.demo.inversion_barrier is not None
                                else scene.inversion_barrier),
        inversion_barrier_stiffness_pa=float(scene.demo.inversion_barrier_stiffness
                                             if scene.demo.inversion_barrier_stiffness is not None
                                             else scene.inversion_barrier_stiffness),
        duration_s=float(times[-1]),
        stage_duration_s=float(scene.demo.duration),
        num_samples=int(len(times)),
        times=times.tolist(),
        engine=dict(substeps=rs.substeps, engine_step_s=rs.step, friction=rs.friction, gravity=demo.gravity.tolist(),
                    bodies={b.name: dict(mass_kg=b.mass, com_m=(b.position + b.com).tolist(),
                                         inertia_kg_m2=b.inertia.tolist(), lin_vel=b.lin_vel.tolist(),
                                         ang_vel=b.ang_vel.tolist()) for b in rs.bodies},
                    kinematic=[o.name for o in rs.kinematic_bodies()]),
        calibration=calib,
        runs={n: entries[n] for n in RUN_NAMES},
        **deviations,
        **angles,
        outcomes_agree=dict(runs=trio, agree=len({labels[n] for n in trio}) <= 1),
        energy_gain_tol=ENERGY_GAIN_TOL,
        unphysical_runs=[n for n in RUN_NAMES if entries[n].get("physical") is False],
        warnings=[calib[e]["note"] for e in ENGINE_NAMES if calib[e].get("note")]
        + [_unphysical_warning(n, entries[n]) for n in RUN_NAMES if entries[n].get("physical") is False],
    )


# ------------------------------------------------------------------------------------------ the table
def calibration_line(cal: dict) -> str:
    if cal.get("target") is None:
        why = cal.get("error", "not asked for")
        return f"none, {why} (engine defaults: " + ", ".join(f"{e} {cal[e]['knob']} = {cal[e]['value']:.6g}"
                                                              for e in ENGINE_NAMES) + ")"
    t = cal["target"]
    src = {"fem_stiff": "FEM stiff", "scene": "stated by the scene"}.get(
        t["source"], f"{t['source']} (stiff FEM failed: {cal['errors']})")
    head = f"{src} e = {t['e_normal']:.4f} ({t['body']} on {', '.join(cal.get('obstacles', []))}, {cal.get('stage', 'construct')})"
    return head + "; " + "; ".join(
        f"{e}: {cal[e]['knob']} = {cal[e]['value']:.6g} -> e = {cal[e]['e_normal']:.4f}"
        + ("" if cal[e]["status"] == "ok" else f" ({cal[e]['status']}, reach {_reach(cal[e]['reach'])})")
        for e in ENGINE_NAMES)


def _reach(reach) -> str:
    if not reach:
        return "-"
    return "[" + ", ".join("no rebound" if e is None else f"{e:.4f}" for e in reach) + "]"


def _run_line(name: str, r: dict, body: str) -> str:
    oc = r.get("outcome")
    label = "-" if not oc else oc["label"]
    fc = r.get("final_com", {}).get(body)
    fcs = "" if fc is None else "(" + ", ".join(f"{v:.4f}" for v in fc) + ")"
    w = r.get("wall_s")
    g = r.get("energy_gain")
    gr = r.get("energy_gain_run")
    gs = "-" if g is None else f"{g if gr is None else max(g, gr):+.1%}"
    ph = {True: "yes", False: "NO", None: "-"}[r.get("physical")]
    return f"{name:22s}{r['status']:9s}{label:20s}{'' if w is None else f'{w:9.2f}':>9s}{gs:>13s}{ph:>10s}   {fcs}"


def format_table(report: dict) -> str:
    """A plain-text table of the runs, the rigid ref-vs-adv deviations and the angles."""
    lines = [f"{report['scene']} ({report['size']}, demo {report['duration_s']:g} s, h = {report['h_s']:g} s, "
             f"{report['engine']['substeps']} engine substeps) — {report['material']['description']}"]
    lines.append("calibration: " + calibration_line(report["calibration"]))
    body = report["angle_rule"]["body"]
    lines.append(f"{'run':22s}{'status':9s}{'outcome':20s}{'wall s':>9s}{'energy gain':>13s}{'physical':>10s}"
                 f"   final com of {body} [m]")
    lines += [_run_line(n, r, body) for n, r in report["runs"].items()]
    lines.append(f"energy gain: the larger of the first contact's and the run's, as a fraction of the run's largest"
                 f" kinetic energy (physical: <= {report.get('energy_gain_tol', ENERGY_GAIN_TOL):.0%}; FEM: the rigid"
                 " part of the motion)")
    lines.append("rigid reference vs adversarial, max over samples [m]: " + ", ".join(
        f"{e} {report['rigid_reference_vs_adversarial_max_m'][e]:.3e}" for e in ENGINE_NAMES)
        + f"  (inputs to {report['rigid_input_digits']} digits; with every bit: " + ", ".join(
        f"{e} {report['rigid_reference_vs_adversarial_unrounded_max_m'][e]:.3e}" for e in ENGINE_NAMES)
        + "; reference vs mass x (1 + 1e-15): " + ", ".join(
        f"{e} {report['rigid_round_off_sensitivity_m'][e]:.3e}" for e in ENGINE_NAMES) + ")")
    ar = report["angle_rule"]
    lines.append(f"angles between directions of {ar['body']} from t = {ar['after_s']:g} s [deg]"
                 f" (after first impact, t = {report['impact_end_s']}):")
    for k, v in report["angles_deg"].items():
        lines.append(f"  {k:44s}{v:9.3f}   {report['angles_after_impact_deg'][k]:9.3f}")
    oa = report["outcomes_agree"]
    bad = [n for n in oa["runs"] if n in report.get("unphysical_runs", [])]
    lines.append(f"outcomes of {', '.join(oa['runs'])} agree: {oa['agree']}"
                 + (f" (but {', '.join(bad)} gained energy: not physical)" if bad else ""))
    for w in report.get("warnings", []):
        lines.append(f"warning: {w}")
    return "\n".join(lines)
