"""Run a :class:`~rbadv.rigid.spec.RigidScene` in MuJoCo (mujoco 4.0.1).

Mapping (see :func:`build_mjcf`; checked in tests/rigid/test_rigid.py):

- a dynamic body is a MuJoCo body with a free joint (``align="false"``) whose frame sits at
  the centre of mass with the mesh frame's orientation, so ``qpos[:3]`` is the com,
  ``qpos[3:7]`` the mesh-frame orientation and ``qvel[:3]`` the com velocity (world);
  ``qvel[3:6]`` is the angular velocity in the *body* frame (converted to world here).
  ``<inertial pos="0 0 0" mass fullinertia>`` is explicit (``inertiafromgeom="false"``;
  MuJoCo stores the eigenvalues and ``iquat``). Its geoms are mesh geoms offset by −com;
  MuJoCo collides every mesh as its convex hull and stores vertices as float32 (~1e-8 m).
- planes are plane geoms, boxes box geoms, the torus a ring of capsules (default; the same
  geometry PyBullet gets) or the ``mujoco.sdf.torus`` plugin (bundled, loaded on import),
  a static concave mesh one thin convex prism per triangle (a single mesh geom, static or
  not, would collide as its hull).
- a kinematic body is a heavy free body (``gravcomp=1``) whose qpos/qvel are overwritten
  with the prescribed motion before every engine step, so contacts see its true velocity.
- contacts come only from explicit ``<pair>`` elements so that friction rows get their own
  ``solreffriction`` (otherwise they relax at the normal ``damping`` rate, which for a
  bouncy contact leaves almost no friction). With strong friction rows the elliptic cone
  takes energy from the normal rebound: calibrate restitution on the scene with its
  friction (measurements: docs/reliability.md §5).
- RK4 by default: free flight is exact (parabola to 1e-12 m, L conserved to 1e-10).
"""
from __future__ import annotations

import numpy as np

from rbadv.runtime.errors import SimulationError
from rbadv.rigid.kinematics import quat_continuous, quat_from_matrix, quat_to_matrix, quat_z_to
from rbadv.rigid.engines import params_or_default
from rbadv.rigid.mujoco_params import MujocoContactParams
from rbadv.rigid.spec import Box, KinematicBody, Plane, RigidScene, StaticMesh, Torus
from rbadv.recording.trajectory import RigidTrajectory

# Contacts come only from explicit <pair> elements (every geom has contype = conaffinity
# = 0): dynamic geoms against everything else, static and kinematic geoms only against
# dynamic ones. Pairs are what let the friction rows have their own solreffriction.


def _f(x) -> str:
    return " ".join(repr(float(v)) for v in np.ravel(x))


def _prism(a, b, c, thickness: float) -> np.ndarray | None:
    """Six vertices of a triangle extruded by ``thickness`` against its normal."""
    n = np.cross(b - a, c - a)
    ln = np.linalg.norm(n)
    if ln < 1e-14:
        return None
    n = n / ln
    tri = np.stack([a, b, c])
    return np.concatenate([tri, tri - thickness * n])


def build_mjcf(scene: RigidScene, params: MujocoContactParams) -> str:
    """The MJCF text of ``scene`` (one model; see the module docstring for the mapping)."""
    p = params
    mu = scene.friction
    fd = p.friction_damping if p.friction_damping is not None else 1.0 / scene.step
    pair_common = (
        f'condim="3" friction="{_f([mu, mu])} 0 0 0" margin="0" gap="0" '
        f'solref="{_f([-p.stiffness, -p.damping])}" '
        f'solimp="{_f([p.impedance, p.impedance])} 0.001 0.5 2" '
        f'solreffriction="{_f([-p.stiffness, -fd])}"'
    )
    assets: list[str] = []
    world: list[str] = []
    extension: list[str] = []
    dyn_geoms: list[list[str]] = []
    other_geoms: list[str] = []

    def mesh_asset(name: str, verts: np.ndarray) -> None:
        # vertices only: MuJoCo builds the convex hull (which it would collide with anyway)
        assets.append(f'<mesh name="{name}" vertex="{_f(verts)}"/>')

    def geom(name: str, attrs: str, inner: str = "") -> str:
        return f'<geom name="{name}" {attrs} contype="0" conaffinity="0" margin="0" gap="0">{inner}</geom>'

    def static(name: str, attrs: str, inner: str = "") -> None:
        other_geoms.append(name)
        world.append(geom(name, attrs, inner))

    for bi, body in enumerate(scene.bodies):
        I = body.inertia
        names = [f"dyn{bi}_part{k}" for k in range(len(body.collision_parts()))]
        for name, part in zip(names, body.collision_parts()):
            mesh_asset(name, part)
        dyn_geoms.append(names)
        world.append(
            f'<body name="dyn{bi}" pos="{_f(body.initial_com())}" quat="{_f(body.quat)}">'
            f'<freejoint name="dyn{bi}_joint" align="false"/>'
            f'<inertial pos="0 0 0" mass="{_f(body.mass)}" '
            f'fullinertia="{_f([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])}"/>'
            + "".join(geom(n, f'type="mesh" mesh="{n}" pos="{_f(-body.com)}"') for n in names)
            + "</body>"
        )

    for oi, ob in enumerate(scene.obstacles):
        if isinstance(ob, Plane):
            static(f"obs{oi}", f'type="plane" size="0 0 1" pos="{_f(ob.point)}" '
                   f'quat="{_f(quat_z_to(ob.normal))}"')
        elif isinstance(ob, Box):
            static(f"obs{oi}", f'type="box" size="{_f(ob.half_extents)}" pos="{_f(ob.center)}" '
                   f'quat="{_f(ob.quat)}"')
        elif isinstance(ob, Torus) and p.torus_mode == "capsules":
            pts = ob.centerline(p.torus_segments)
            for k in range(len(pts)):
                ends = np.concatenate([pts[k], pts[(k + 1) % len(pts)]])
                static(f"obs{oi}_cap{k}", f'type="capsule" size="{_f(ob.minor_radius)}" fromto="{_f(ends)}"')
        elif isinstance(ob, Torus):
            inst = f"obs{oi}_sdf"
            extension.append(
                f'<instance name="{inst}"><config key="radius1" value="{_f(ob.major_radius)}"/>'
                f'<config key="radius2" value="{_f(ob.minor_radius)}"/></instance>'
            )
            assets.append(f'<mesh name="{inst}"><plugin instance="{inst}"/></mesh>')
            static(f"obs{oi}", f'type="sdf" mesh="{inst}" pos="{_f(ob.center)}" '
                   f'quat="{_f(quat_from_matrix(ob.frame()))}"', f'<plugin instance="{inst}"/>')
        elif isinstance(ob, StaticMesh) and p.static_mesh_mode == "hull":
            mesh_asset(f"obs{oi}", ob.vertices)
            static(f"obs{oi}", f'type="mesh" mesh="obs{oi}"')
        elif isinstance(ob, StaticMesh):
            V = ob.vertices
            for k, (i, j, l) in enumerate(ob.faces):
                pr = _prism(V[i], V[j], V[l], p.prism_thickness)
                if pr is not None:
                    mesh_asset(f"obs{oi}_tri{k}", pr)
                    static(f"obs{oi}_tri{k}", f'type="mesh" mesh="obs{oi}_tri{k}"')
        elif isinstance(ob, KinematicBody):
            o, q, _, _ = ob.motion.frame_state(0.0)
            names = [f"kin{oi}_part{k}" for k in range(len(ob.collision_parts()))]
            for name, part in zip(names, ob.collision_parts()):
                mesh_asset(name, part)
            other_geoms.extend(names)
            M = p.kinematic_mass
            world.append(
                f'<body name="kin{oi}" pos="{_f(o)}" quat="{_f(q)}" gravcomp="1">'
                f'<freejoint name="kin{oi}_joint" align="false"/>'
                f'<inertial pos="0 0 0" mass="{_f(M)}" diaginertia="{_f([M, M, M])}"/>'
                + "".join(
                    geom(n, f'type="mesh" mesh="{n}" pos="{_f(ob.motion.mesh_offset)}"') for n in names
                )
                + "</body>"
            )
        else:  # pragma: no cover - RigidScene validates types
            raise ValueError(f"obstacles: unsupported type {type(ob).__name__}")

    # explicit contact pairs: each dynamic geom with every static/kinematic geom and with
    # the geoms of every other dynamic body
    pairs = []
    for bi, mine in enumerate(dyn_geoms):
        partners = other_geoms + [g for later in dyn_geoms[bi + 1 :] for g in later]
        for g1 in mine:
            for g2 in partners:
                pairs.append(f'<pair geom1="{g1}" geom2="{g2}" {pair_common}/>')

    ext = ""
    if extension:
        ext = '<extension><plugin plugin="mujoco.sdf.torus">' + "".join(extension) + "</plugin></extension>"
    return (
        '<mujoco model="rbadv">'
        '<compiler angle="radian" inertiafromgeom="false" boundmass="0" boundinertia="0"/>'
        f'<option timestep="{_f(scene.step)}" gravity="{_f(scene.gravity)}" integrator="{p.integrator}" '
        f'cone="{p.cone}" iterations="{p.solver_iterations}" tolerance="{_f(p.solver_tolerance)}" '
        'density="0" viscosity="0">'
        + ("" if p.native_ccd else '<flag nativeccd="disable"/>')
        + '</option><size memory="64M"/>'
        + ext
        + "<asset>"
        + "".join(assets)
        + "</asset><worldbody>"
        + "".join(world)
        + "</worldbody><contact>"
        + "".join(pairs)
        + "</contact></mujoco>"
    )


def build_model(scene: RigidScene, params: MujocoContactParams | None = None):
    """Compile ``scene`` into ``(mujoco.MjModel, mujoco.MjData)`` set to the initial state."""
    import mujoco

    params = params or MujocoContactParams()
    model = mujoco.MjModel.from_xml_string(build_mjcf(scene, params))
    data = mujoco.MjData(model)
    for bi, body in enumerate(scene.bodies):
        jid = model.joint(f"dyn{bi}_joint").id
        qa, va = model.jnt_qposadr[jid], model.jnt_dofadr[jid]
        data.qpos[qa : qa + 3] = body.initial_com()
        data.qpos[qa + 3 : qa + 7] = body.quat
        data.qvel[va : va + 3] = body.lin_vel
        data.qvel[va + 3 : va + 6] = quat_to_matrix(body.quat).T @ body.ang_vel
    _set_kinematic(model, data, scene, 0.0)
    mujoco.mj_forward(model, data)
    return model, data


def _kinematic_slots(model, scene: RigidScene):
    out = []
    for oi, ob in enumerate(scene.obstacles):
        if isinstance(ob, KinematicBody):
            jid = model.joint(f"kin{oi}_joint").id
            out.append((ob, model.jnt_qposadr[jid], model.jnt_dofadr[jid]))
    return out


def _set_kinematic(model, data, scene: RigidScene, t: float, slots=None) -> None:
    for ob, qa, va in slots if slots is not None else _kinematic_slots(model, scene):
        o, q, v, w = ob.motion.frame_state(t)
        data.qpos[qa : qa + 3] = o
        data.qpos[qa + 3 : qa + 7] = q
        data.qvel[va : va + 3] = v
        data.qvel[va + 3 : va + 6] = quat_to_matrix(q).T @ w


def simulate_mujoco(
    scene: RigidScene, params: MujocoContactParams | None = None
) -> dict[str, RigidTrajectory]:
    """Simulate ``scene`` in MuJoCo; one :class:`RigidTrajectory` per dynamic body, sampled
    exactly at ``scene.sample_times`` (engine step dt/substeps)."""
    import mujoco

    params = params_or_default(MujocoContactParams, params)
    model, data = build_model(scene, params)
    slots = _kinematic_slots(model, scene)
    adr = []
    for bi in range(len(scene.bodies)):
        jid = model.joint(f"dyn{bi}_joint").id
        adr.append((model.jnt_qposadr[jid], model.jnt_dofadr[jid]))
    steps = scene.sample_steps()
    S = len(steps)
    nb = len(scene.bodies)
    qpos = np.empty((S, nb, 7))
    qvel = np.empty((S, nb, 6))
    h = scene.step
    k = 0
    for s, target in enumerate(steps):
        while k < target:
            if slots:
                _set_kinematic(model, data, scene, k * h, slots)
            mujoco.mj_step(model, data)
            k += 1
            if not (np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()):
                raise SimulationError(f"mujoco: non-finite state at step {k} (t = {k * h} s)")
        for bi, (qa, va) in enumerate(adr):
            qpos[s, bi] = data.qpos[qa : qa + 7]
            qvel[s, bi] = data.qvel[va : va + 6]
    bad = [int(i) for i in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_CONTACTFULL,
                            mujoco.mjtWarning.mjWARN_CNSTRFULL, mujoco.mjtWarning.mjWARN_BADQPOS,
                            mujoco.mjtWarning.mjWARN_BADQVEL)]
    for i in bad:
        if data.warning[i].number > 0:
            raise SimulationError(
                f"mujoco: warning {mujoco.mjtWarning(i).name} raised {data.warning[i].number} times"
            )
    out = {}
    times = scene.sample_times.copy()
    for bi, body in enumerate(scene.bodies):
        q = quat_continuous(qpos[:, bi, 3:7])
        R = quat_to_matrix(q)
        out[body.name] = RigidTrajectory(
            times=times,
            com=qpos[:, bi, :3].copy(),
            quat=q,
            lin_vel=qvel[:, bi, :3].copy(),
            ang_vel=np.einsum("sij,sj->si", R, qvel[:, bi, 3:6]),
            name=body.name,
            source="mujoco",
        )
    return out
