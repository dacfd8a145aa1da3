"""Rigid engines (MuJoCo 4.0.1, PyBullet 3.2.7) against analytic motion and each other."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from rbadv.rigid import (
    Box,
    ConstantSpin,
    KinematicBody,
    MujocoContactParams,
    Plane,
    PrescribedMotion,
    PybulletContactParams,
    RigidBody,
    RigidScene,
    StaticMesh,
    Torus,
    calibrate_restitution,
    first_impact,
    measure_restitution,
    simulate,
)
from rbadv.rigid.kinematics import (
    principal_frame,
    quat_angle,
    quat_conjugate,
    quat_from_axis_angle,
    quat_from_matrix,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    rigid_from_moments,
)

ENGINES = ["mujoco", "pybullet"]
BALL_R = 0.121
BALL_MASS = 2500.0 * 4.0 / 3.0 * np.pi * BALL_R**3
_ICO = trimesh.creation.icosphere(subdivisions=2, radius=BALL_R)


def _ball(name="ball", **kw) -> RigidBody:
    inertia = 0.4 * BALL_MASS * BALL_R**2 * np.eye(3)
    return RigidBody(name, _ICO.vertices, _ICO.faces, BALL_MASS, np.zeros(3), inertia, **kw)


def _moments_of(mesh: trimesh.Trimesh, rho: float):
    """Ten moments (m0, m1, m2 = ∫ρ x xᵀ) of a uniform closed mesh about its mesh origin."""
    mp = mesh.mass_properties
    m0 = mp["volume"] * rho
    c = np.asarray(mp["center_mass"])
    inertia = np.asarray(mp["inertia"]) * rho
    m2c = 0.5 * np.trace(inertia) * np.eye(3) - inertia
    return m0, m0 * c, m2c + m0 * np.outer(c, c)


def _asymmetric_mesh(seed=3) -> trimesh.Trimesh:
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(40, 3)) * [0.12, 0.07, 0.05] + [0.02, -0.01, 0.015]
    return trimesh.convex.convex_hull(pts)


def _asymmetric_body(mesh=None, **kw) -> RigidBody:
    mesh = mesh if mesh is not None else _asymmetric_mesh()
    return RigidBody.from_moments("b", mesh.vertices, mesh.faces, *_moments_of(mesh, 2500.0), **kw)


def _angular_momentum(traj, inertia):
    R = quat_to_matrix(traj.quat)
    return np.einsum("sij,jk,slk,sl->si", R, inertia, R, traj.ang_vel)


# ----------------------------------------------------------------------------- kinematics
def test_quaternion_helpers_round_trip():
    """Quaternion product, conjugate, matrix round trips and angles agree with rotation matrices."""
    rng = np.random.default_rng(0)
    a, b = quat_normalize(rng.normal(size=(2, 4)))
    Ra, Rb = quat_to_matrix(a), quat_to_matrix(b)
    assert np.allclose(quat_to_matrix(quat_multiply(a, b)), Ra @ Rb, atol=1e-14)
    assert np.allclose(quat_to_matrix(quat_conjugate(a)), Ra.T, atol=1e-14)
    q = quat_from_matrix(Ra)
    assert quat_angle(q, a) < 1e-7
    assert abs(quat_angle(a, quat_multiply(quat_from_axis_angle([0, 0, 1], 0.3), a)) - 0.3) < 1e-12
    assert abs(quat_angle(a, quat_multiply(quat_from_axis_angle([1, 2, 3], 1e-9), a)) - 1e-9) < 1e-16
    from rbadv.scene.outcome import angle_between_deg

    assert abs(angle_between_deg([1, 0, 0], [1, 1, 0]) - 45.0) < 1e-13
    assert abs(angle_between_deg([1, 0, 0], [1, 1e-9, 0]) - np.degrees(1e-9)) < 1e-20  # arccos gives 0 here
    with pytest.raises(ValueError, match="quat"):
        quat_to_matrix([0, 0, 0, 0])


def test_rigid_from_moments_box_and_principal_frame():
    """A 0.05 m cube's ten moments give its mass, centre and I = m a²/6; axes have det +1."""
    a, rho = 0.05, 2500.0
    box = trimesh.creation.box([a, a, a])
    box.apply_translation([0.3, -0.2, 0.1])
    m0, m1, m2 = _moments_of(box, rho)
    mass, com, inertia = rigid_from_moments(m0, m1, m2)
    assert abs(mass - rho * a**3) < 1e-12
    assert np.allclose(com, [0.3, -0.2, 0.1], atol=1e-14)
    assert np.allclose(inertia, mass * a**2 / 6 * np.eye(3), rtol=1e-9, atol=1e-16)
    rng = np.random.default_rng(1)
    R0 = quat_to_matrix(quat_normalize(rng.normal(size=4)))
    I = R0 @ np.diag([1.0, 2.0, 2.5]) @ R0.T
    w, R = principal_frame(I)
    assert np.allclose(w, [1.0, 2.0, 2.5]) and abs(np.linalg.det(R) - 1) < 1e-12
    assert np.allclose(R @ np.diag(w) @ R.T, I, atol=1e-14)
    with pytest.raises(ValueError, match="triangle"):
        principal_frame(np.diag([1.0, 1.0, 3.0]))
    with pytest.raises(ValueError, match="m0"):
        rigid_from_moments(0.0, m1, m2)


def test_scene_validation_names_the_field():
    """Bad inputs raise ValueError naming the field (mass, quaternion, sample grid, names)."""
    with pytest.raises(ValueError, match="ball.mass"):
        dataclasses.replace(_ball(), mass=-1.0)
    with pytest.raises(ValueError, match="ball.quat"):
        _ball(quat=[1.0, 1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="sample_times"):
        RigidScene([_ball()], dt=0.01, substeps=10, duration=0.1, sample_times=[0.0, 0.00105])
    with pytest.raises(ValueError, match="unique"):
        RigidScene([_ball(), _ball()])
    with pytest.raises(ValueError, match="damping"):
        MujocoContactParams(damping=-1.0)
    with pytest.raises(ValueError, match="restitution"):
        PybulletContactParams(restitution=1.5)
    with pytest.raises(ValueError, match="major_radius"):
        Torus([0, 0, 0], [0, 0, 1], 0.01, 0.02)


# ----------------------------------------------------------------------------- what the engines hold
def test_mujoco_holds_the_explicit_inertia_and_geometry():
    """MuJoCo keeps the given mass, com (body frame at the com) and inertia eigenvalues, and
    the hull vertices land where the mesh frame pose puts them (to float32 rounding)."""
    import mujoco

    from rbadv.rigid.mujoco_engine import build_model

    q0 = quat_normalize([1.0, 0.3, -0.2, 0.5])
    body = _asymmetric_body(position=[0.1, 0.2, 0.3], quat=q0)
    model, data = build_model(RigidScene([body]), MujocoContactParams())
    assert model.body_mass[1] == body.mass
    assert np.all(model.body_ipos[1] == 0.0)
    R_i = quat_to_matrix(model.body_iquat[1])
    held = R_i @ np.diag(model.body_inertia[1]) @ R_i.T
    assert np.allclose(held, body.inertia, rtol=1e-12, atol=1e-15 * np.abs(body.inertia).max())
    assert np.allclose(data.qpos[:3], body.initial_com(), atol=1e-15)
    gid = model.geom("dyn0_part0").id
    adr, n = model.mesh_vertadr[model.geom_dataid[gid]], model.mesh_vertnum[model.geom_dataid[gid]]
    world = data.geom_xpos[gid] + model.mesh_vert[adr : adr + n] @ data.geom_xmat[gid].reshape(3, 3).T
    expected = body.position + body.vertices @ quat_to_matrix(q0).T
    dist = np.linalg.norm(world[:, None, :] - expected[None, :, :], axis=2).min(axis=1)
    assert dist.max() < 1e-7  # float32 vertex storage
    assert mujoco.mj_version() >= 0


def test_pybullet_holds_the_explicit_inertia_and_frames():
    """PyBullet keeps mass, principal moments, inertial frame (com, principal axes), zero
    margin, and reports the base pose as the inertial frame's (com, q_mesh ⊗ q_principal)."""
    from rbadv.rigid.pybullet_engine import dynamics_info

    q0 = quat_normalize([1.0, 0.3, -0.2, 0.5])
    body = _asymmetric_body(position=[0.1, 0.2, 0.3], quat=q0, lin_vel=[1, 2, 3], ang_vel=[0.5, -1, 2])
    (info,) = dynamics_info(RigidScene([body], friction=0.36), PybulletContactParams(restitution=0.64))
    w, R = principal_frame(body.inertia)
    assert info["mass"] == body.mass
    assert np.allclose(info["inertia_diagonal"], w, rtol=1e-14)
    assert np.allclose(info["inertial_pos"], body.com, atol=1e-15)
    assert quat_angle(info["inertial_quat"], quat_from_matrix(R)) < 1e-7
    assert info["collision_margin"] == 0.0
    assert abs(info["restitution"] - 0.8) < 1e-12 and abs(info["lateral_friction"] - 0.6) < 1e-12
    assert np.allclose(info["base_position"], body.initial_com(), atol=1e-14)
    assert quat_angle(info["base_quat"], quat_multiply(q0, quat_from_matrix(R))) < 1e-7
    assert np.allclose(info["base_lin_vel"], body.lin_vel) and np.allclose(info["base_ang_vel"], body.ang_vel)


# ----------------------------------------------------------------------------- free flight
@pytest.mark.parametrize("engine", ENGINES)
def test_free_flight_parabola(engine):
    """A spinning body in gravity: the com follows the integrator's own closed form — exact
    for MuJoCo's RK4, x0 + v0 t + ½ g t² + ½ g h t for semi-implicit Euler (PyBullet)."""
    body = _asymmetric_body(position=[0, 0, 1], lin_vel=[1.0, -0.5, 4.0], ang_vel=[3, 5, 1])
    scene = RigidScene([body], gravity=[0.3, 0, -9.8], dt=0.01, substeps=10, duration=0.8)
    tr = simulate(engine, scene)["b"]
    t, g, h = tr.times[:, None], scene.gravity, scene.step
    exact = body.initial_com() + t * body.lin_vel + 0.5 * t**2 * g
    if engine == "pybullet":
        exact = exact + 0.5 * h * t * g
    assert np.abs(tr.com - exact).max() < 1e-12
    assert np.abs(tr.lin_vel - (body.lin_vel + t * g)).max() < 1e-12
    assert tr.source == engine and tr.quat.shape == (len(t), 4)


@pytest.mark.parametrize("engine", ENGINES)
def test_no_speed_clamp(engine):
    """Nothing caps speeds: 150 m/s and a 150 rad/s spin stay (PyBullet's multibody clamps
    every coordinate velocity to 100 unless told otherwise)."""
    body = _ball(lin_vel=[150.0, 0, 0], ang_vel=[0, 0, 150.0])
    scene = RigidScene([body], gravity=[0, 0, 0], dt=0.01, substeps=10, duration=0.05)
    tr = simulate(engine, scene)["ball"]
    assert np.allclose(tr.lin_vel[-1], [150.0, 0, 0]) and np.allclose(tr.ang_vel[-1], [0, 0, 150.0])


def test_torque_free_spin_conserves_momentum_and_engines_agree():
    """An asymmetric body tumbling without gravity: MuJoCo (RK4) conserves L = R I Rᵀ ω to
    1e-10; PyBullet (first order in rotation) to O(h); the engines' orientations agree to
    O(h) and their com tracks are identical straight lines."""
    body = _asymmetric_body(position=[0.2, 0, 1], quat=quat_normalize([1, 0.2, 0.3, 0.1]),
                            lin_vel=[0.5, 0, 0.1], ang_vel=[3, 5, 1])

    def scene(substeps):
        return RigidScene([body], gravity=[0, 0, 0], dt=0.01, substeps=substeps, duration=0.5)

    mj = simulate("mujoco", scene(10))["b"]
    L = _angular_momentum(mj, body.inertia)
    assert np.abs(L - L[0]).max() < 1e-10 * np.linalg.norm(L[0])
    errors = []
    for substeps in (10, 100, 1000):
        pb = simulate("pybullet", scene(substeps))["b"]
        assert np.abs(pb.com - mj.com).max() < 1e-10  # round-off summed over steps
        Lp = _angular_momentum(pb, body.inertia)
        assert np.abs(Lp - L[0]).max() < 5.0 * scene(substeps).step * np.linalg.norm(L[0])
        errors.append(quat_angle(pb.quat, mj.quat).max())
    assert errors[-1] < 1e-4
    assert 5 < errors[0] / errors[1] < 20 and 5 < errors[1] / errors[2] < 20  # first order


# ----------------------------------------------------------------------------- identical moments
@pytest.mark.parametrize("engine", ENGINES)
def test_identical_moments_identical_motion_with_contacts(engine):
    """Same surface (vertices reordered) and the same ten moments up to 1e-14 relative noise:
    the trajectories through bounces off a plane and a box with friction agree to 1e-9 m.
    (MuJoCo amplifies the noise: 1e-13 gave 2.2e-10 m and 2.7e-9 rad; PyBullet 6e-14 m; with
    libccd's collision, MuJoCo's default here, 1e-14 gives 1.1e-9 rad.)"""
    mesh = _asymmetric_mesh()
    m0, m1, m2 = _moments_of(mesh, 2500.0)
    rng = np.random.default_rng(7)
    perm = rng.permutation(len(mesh.vertices))
    d = 1e-14 * rng.normal(size=(3, 3))
    kw = dict(position=[0, 0, 0.5], quat=quat_normalize([1, 0.3, 0.2, 0.1]),
              lin_vel=[3.0, 0.3, -2.0], ang_vel=[4, -6, 3])
    ref = RigidBody.from_moments("b", mesh.vertices, mesh.faces, m0, m1, m2, **kw)
    adv = RigidBody.from_moments(
        "b", mesh.vertices[perm], np.argsort(perm)[mesh.faces],
        m0 * (1 + 1e-14), m1 * (1 - 1e-14), m2 * (1 + 0.5 * (d + d.T)), **kw,
    )
    obstacles = [Plane([0, 0, 1], [0, 0, 0]), Box([0.7, 0, 0.3], [0.05, 1, 0.3])]

    def scene(b):
        return RigidScene([b], obstacles, dt=0.01, substeps=100, duration=0.5, friction=0.3)

    a, b = simulate(engine, scene(ref))["b"], simulate(engine, scene(adv))["b"]
    assert np.abs(a.com - b.com).max() <= 1e-9
    assert quat_angle(a.quat, b.quat).max() <= 2e-9
    assert a.com[:, 2].min() < 0.2 and a.lin_vel[-1, 0] < 0  # it hit the plane and the box


# ----------------------------------------------------------------------------- restitution
def _drop_scene(vt=0.0, mu=0.0, fine=False):
    def make():
        ball = _ball(position=[0, 0, BALL_R + 0.3], lin_vel=[vt, 0, -3.0])
        times = np.arange(0, 3001) * 1e-4 if fine else None
        return RigidScene([ball], [Plane([0, 0, 1], [0, 0, 0])], dt=0.01, substeps=100,
                          duration=0.3, sample_times=times, friction=mu)
    return make


def test_sphere_bounce_restitution_set_by_parameters():
    """A ball dropped on a plane rebounds with e set by the contact parameters: MuJoCo's e
    falls with damping (≈1 undamped), PyBullet's e equals its restitution to 2e-3; coarse
    (0.01 s) sampling measures the same e as every engine step."""
    es = [measure_restitution("mujoco", _drop_scene(), MujocoContactParams(damping=z * 2 * np.sqrt(1e7)))[0]
          for z in (0.0, 0.1, 0.5)]
    assert abs(es[0] - 1.0) < 2e-3 and es[0] > es[1] > es[2] > 0.1
    for r in (0.5, 0.9):
        e, ratio = measure_restitution("pybullet", _drop_scene(), PybulletContactParams(restitution=r))
        assert abs(e - r) < 2e-3 and ratio is None
    p = MujocoContactParams(damping=0.2 * 2 * np.sqrt(1e7))
    coarse = measure_restitution("mujoco", _drop_scene(), p)[0]
    fine = measure_restitution("mujoco", _drop_scene(fine=True), p)[0]
    assert abs(coarse - fine) < 1e-6


@pytest.mark.parametrize("engine", ENGINES)
def test_oblique_bounce_with_friction_reaches_rolling(engine):
    """An oblique bounce with μ = 0.3: the solid ball leaves rolling, tangential ratio 5/7
    (Coulomb: enough friction for 2/7 of v_t), in both engines."""
    _, ratio = measure_restitution(engine, _drop_scene(vt=2.0, mu=0.3))
    assert abs(ratio - 5.0 / 7.0) < 0.02


@pytest.mark.parametrize("engine", ENGINES)
def test_calibrate_restitution_hits_target(engine):
    """The 1-D calibration finds parameters whose measured rebound is the target e."""
    params, e = calibrate_restitution(engine, 0.7, _drop_scene(), tol=1e-3, return_measure=True)
    assert abs(e - 0.7) <= 1e-3
    assert abs(measure_restitution(engine, _drop_scene(), params)[0] - 0.7) <= 1e-3
    with pytest.raises(ValueError, match="target_e"):
        calibrate_restitution(engine, 1.5, _drop_scene())


def test_first_impact_needs_an_impact():
    """A trajectory in free flight has no impact: ValueError, not a made-up number."""
    scene = RigidScene([_ball(position=[0, 0, 5])], dt=0.01, substeps=10, duration=0.2)
    tr = simulate("pybullet", scene)["ball"]
    with pytest.raises(ValueError, match="no impact"):
        first_impact(tr, scene.gravity)


# ----------------------------------------------------------------------------- obstacles
RIM = Torus([0, 0, 3.048], [0, 0, 1], 0.4572 / 2 + 0.01, 0.01)
RIM_MODES = [("mujoco", MujocoContactParams(torus_mode="capsules")),
             ("mujoco", MujocoContactParams(torus_mode="sdf")),
             ("pybullet", PybulletContactParams(torus_mode="capsules")),
             ("pybullet", PybulletContactParams(torus_mode="mesh"))]


@pytest.mark.parametrize("engine,params", RIM_MODES, ids=lambda x: getattr(x, "torus_mode", x))
def test_ball_through_and_off_the_rim(engine, params):
    """Both engines see the torus: a centred ball falls through the hoop untouched, one
    offset by 0.3 m hits the rim and is thrown outward and up."""
    def run(x0):
        ball = _ball(position=[x0, 0, 3.5], lin_vel=[0, 0, -3.0])
        return simulate(engine, RigidScene([ball], [RIM], dt=0.01, substeps=100, duration=0.5), params)["ball"]

    through = run(0.0)
    assert np.abs(through.lin_vel[-1] - [0, 0, -3.0 - 9.8 * 0.5]).max() < 1e-9
    off = run(0.3)
    assert off.com[-1, 0] > 1.0 and off.com[-1, 2] > RIM.center[2]


@pytest.mark.parametrize("engine", ENGINES)
def test_box_bin_catches_a_ball(engine):
    """A bin of five boxes catches a ball tossed in (low restitution): it ends inside."""
    wall = 0.02
    bin_ = [Box([0, 0, -wall], [0.4, 0.4, wall], name="floor")] + [
        Box(c, he, name=f"wall{i}") for i, (c, he) in enumerate([
            ([0.4 + wall, 0, 0.2], [wall, 0.4 + 2 * wall, 0.2]),
            ([-0.4 - wall, 0, 0.2], [wall, 0.4 + 2 * wall, 0.2]),
            ([0, 0.4 + wall, 0.2], [0.4, wall, 0.2]),
            ([0, -0.4 - wall, 0.2], [0.4, wall, 0.2]),
        ])
    ]
    ball = _ball(position=[-0.2, 0.1, 0.8], lin_vel=[1.5, 0.4, 0.0])
    scene = RigidScene([ball], bin_, dt=0.01, substeps=100, duration=1.5, friction=0.3)
    params = MujocoContactParams(damping=2 * np.sqrt(1e7)) if engine == "mujoco" else PybulletContactParams(restitution=0.1)
    tr = simulate(engine, scene, params)["ball"]
    assert np.all(np.abs(tr.com[-1, :2]) < 0.4 - BALL_R + 1e-3)
    assert abs(tr.com[-1, 2] - BALL_R) < 2e-3
    assert tr.com[:, 0].max() > 0.4 - BALL_R - 1e-3  # it did reach the far wall


def _open_bin_mesh(half=0.4, height=0.4):
    """Inner surface of an open-top bin (floor and four walls), normals into the cavity."""
    h, t = half, height
    V = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0],
                  [-h, -h, t], [h, -h, t], [h, h, t], [-h, h, t]], dtype=float)
    quads = [(0, 1, 2, 3), (0, 4, 5, 1), (1, 5, 6, 2), (2, 6, 7, 3), (3, 7, 4, 0)]
    F = []
    for a, b, c, d in quads:
        F += [(a, b, c), (a, c, d)]
    return V, np.array(F)


@pytest.mark.parametrize("engine,params", [("mujoco", MujocoContactParams(static_mesh_mode="triangles", damping=6000.0)),
                                           ("pybullet", PybulletContactParams(restitution=0.1))],
                         ids=["mujoco", "pybullet"])
def test_concave_static_mesh_catches_a_ball(engine, params):
    """A concave static mesh (an open bin) keeps its concavity: the ball lands on the floor
    inside. (As one MuJoCo mesh geom it would be its hull: the ball rests on the lid.)"""
    V, F = _open_bin_mesh()
    ball = _ball(position=[0, 0, 0.8])
    scene = RigidScene([ball], [StaticMesh(V, F, name="bin")], dt=0.01, substeps=100, duration=0.8)
    assert abs(simulate(engine, scene, params)["ball"].com[-1, 2] - BALL_R) < 2e-3
    if engine == "mujoco":
        hull = simulate(engine, scene, dataclasses.replace(params, static_mesh_mode="hull"))["ball"]
        assert abs(hull.com[-1, 2] - (0.4 + BALL_R)) < 2e-3


@pytest.mark.parametrize("engine", ENGINES)
def test_convex_parts_keep_a_gap(engine):
    """A dumbbell of two cubes given as two convex parts straddles a thin wall and falls to
    the ground; as one convex hull it lands on top of the wall."""
    a = trimesh.creation.box([0.1, 0.1, 0.1])
    left, right = a.copy(), a.copy()
    left.apply_translation([-0.2, 0, 0])
    right.apply_translation([0.2, 0, 0])
    both = trimesh.util.concatenate([left, right])
    m0, m1, m2 = (x + y for x, y in zip(_moments_of(left, 1000.0), _moments_of(right, 1000.0)))
    wall = Box([0, 0, 0.1], [0.05, 0.5, 0.1])
    params = MujocoContactParams(damping=2 * np.sqrt(1e7)) if engine == "mujoco" else PybulletContactParams(restitution=0.0)
    finals = []
    for parts in (None, [(left.vertices, left.faces), (right.vertices, right.faces)]):
        body = RigidBody.from_moments("d", both.vertices, both.faces, m0, m1, m2,
                                      position=[0, 0, 0.5], convex_parts=parts)
        scene = RigidScene([body], [Plane([0, 0, 1], [0, 0, 0]), wall], dt=0.01, substeps=100, duration=0.6)
        finals.append(simulate(engine, scene, params)["d"].com[-1, 2])
    assert abs(finals[0] - 0.25) < 2e-3 and abs(finals[1] - 0.05) < 2e-3


# ----------------------------------------------------------------------------- kinematic bodies
@pytest.mark.parametrize("engine", ENGINES)
def test_kinematic_paddle_pushes_with_its_velocity(engine):
    """A paddle driven at V = 2 m/s strikes a resting ball (no gravity): the ball leaves at
    (1 + e) V, as off an infinitely heavy wall, so contact sees the driven velocity."""
    r, m = 0.05, 0.5
    ico = trimesh.creation.icosphere(subdivisions=2, radius=r)
    pad = trimesh.creation.box([0.05, 0.6, 0.6])
    V = 2.0
    motion = PrescribedMotion(lambda t: ([-0.3 + V * t, 0, 0], [1, 0, 0, 0], [V, 0, 0], [0, 0, 0]))
    ball = RigidBody("ball", ico.vertices, ico.faces, m, np.zeros(3), 0.4 * m * r * r * np.eye(3))
    scene = RigidScene([ball], [KinematicBody("paddle", pad.vertices, pad.faces, motion)],
                       gravity=[0, 0, 0], dt=0.01, substeps=100, duration=0.3)
    params = MujocoContactParams(damping=0.0) if engine == "mujoco" else PybulletContactParams(restitution=1.0)
    v = simulate(engine, scene, params)["ball"].lin_vel[-1]
    assert abs(v[0] - 2 * V) < 5e-3 and np.abs(v[1:]).max() < 1e-6


def test_spinning_bat_hits_ball_same_in_both_engines():
    """A bar spinning about z through the origin (ConstantSpin) bats a resting ball; both
    engines send it off at the same velocity (within 1 %), faster than the bar's tip speed
    at the contact radius."""
    r, m = 0.05, 0.5
    ico = trimesh.creation.icosphere(subdivisions=2, radius=r)
    bar = trimesh.creation.box([1.0, 0.06, 0.06])
    q0 = quat_from_axis_angle([0, 0, 1], -0.2)
    spin = ConstantSpin(pivot=[0, 0, 0], axis=[0, 0, 1], omega=5.0,
                        position=quat_to_matrix(q0) @ [0.5, 0, 0], quat=q0)
    bat = KinematicBody("bat", bar.vertices, bar.faces, spin)
    ball = RigidBody("ball", ico.vertices, ico.faces, m, np.zeros(3), 0.4 * m * r * r * np.eye(3),
                     position=[0.8, 0.3, 0])
    scene = RigidScene([ball], [bat], gravity=[0, 0, 0], dt=0.01, substeps=100, duration=0.3)
    vm = simulate("mujoco", scene, MujocoContactParams(damping=0.0))["ball"].lin_vel[-1]
    vp = simulate("pybullet", scene, PybulletContactParams(restitution=1.0))["ball"].lin_vel[-1]
    assert np.linalg.norm(vm - vp) < 0.01 * np.linalg.norm(vm)
    assert np.linalg.norm(vm) > 5.0 * 0.8
    p, q = bat.mesh_pose(0.1)
    assert np.allclose(p, quat_to_matrix(quat_from_axis_angle([0, 0, 1], 0.5)) @ spin.position)
    assert quat_angle(q, quat_multiply(quat_from_axis_angle([0, 0, 1], 0.5), q0)) < 1e-12


def test_pybullet_clients_are_independent():
    """simulate_pybullet opens and closes its own DIRECT client: a client the caller holds
    keeps working, and two runs give bit-identical results."""
    import pybullet

    mine = pybullet.connect(pybullet.DIRECT)
    try:
        scene = _drop_scene()()
        a = simulate("pybullet", scene)["ball"]
        b = simulate("pybullet", scene)["ball"]
        assert np.array_equal(a.com, b.com)
        assert pybullet.isConnected(physicsClientId=mine)
        assert pybullet.getNumBodies(physicsClientId=mine) == 0
    finally:
        pybullet.disconnect(physicsClientId=mine)


# ----------------------------------------------------------------------------- energy (issue 18)
def _spinning_box_scene(duration=0.4):
    """The issue's small body: a 2 cm box, tilted and spinning, thrown with friction 0.3 onto a
    table from 5 cm. At the engines' elastic ends (MuJoCo damping 0, PyBullet restitution 1) both
    gain energy in it (docs/reliability.md#1-rigid-runs-that-stay-physical)."""
    from scipy.spatial.transform import Rotation

    a = 0.02
    V = np.array([[x, y, z] for x in (-a / 2, a / 2) for y in (-a / 2, a / 2) for z in (-a / 2, a / 2)])
    F = trimesh.convex.convex_hull(V).faces
    m = 2500.0 * a**3
    q = Rotation.from_euler("xyz", [74.0, 14.0, 36.0], degrees=True).as_quat()[[3, 0, 1, 2]]
    box = RigidBody("box", V, F, m, np.zeros(3), m * a * a / 6 * np.eye(3), position=[0, 0, 0.05], quat=q,
                    lin_vel=[0.3, 0, 0], ang_vel=[-4.8, -7.2, -5.2])
    return RigidScene([box], [Plane([0, 0, 1], [0, 0, 0])], dt=0.005, substeps=50, duration=duration, friction=0.3)


@pytest.mark.parametrize("engine", ENGINES)
def test_energy_of_an_elastic_ball_stays_within_the_tolerance(engine):
    """A ball dropped on a plane at each engine's elastic end: its mechanical energy is recorded at
    every sample, the first contact is found, and the gain (noise of the contact model) stays far
    below the tolerance, so the run counts as physical."""
    from rbadv.rigid.energy import ENERGY_GAIN_TOL, first_contact_energy

    scene = _drop_scene()()
    params = MujocoContactParams(damping=0.0) if engine == "mujoco" else PybulletContactParams(restitution=1.0)
    rec = first_contact_energy(simulate(engine, scene, params), scene.bodies, scene.gravity)
    assert rec["energy_J"].shape == (len(scene.sample_times),)
    E0 = 0.5 * BALL_MASS * 9.0 + BALL_MASS * 9.8 * (BALL_R + 0.3)
    assert rec["energy_initial_J"] == pytest.approx(E0, rel=1e-9)
    assert 0.0 < rec["contact_t_in_s"] < rec["contact_t_out_s"] < 0.2
    assert abs(rec["energy_gain"]) < 0.1 * ENERGY_GAIN_TOL and rec["energy_gain_run"] < 0.1 * ENERGY_GAIN_TOL
    assert rec["physical"] is True


@pytest.mark.parametrize("engine", ENGINES)
def test_spinning_box_gains_energy_at_the_elastic_end_and_calibration_avoids_it(engine):
    """The issue's case: with the elastic end the box gains energy (flagged unphysical); a
    calibration to a target above the engine's reach does not take that end but the closest
    setting that gains none, says so in one line, and that setting's run is physical."""
    from rbadv.rigid.energy import ENERGY_GAIN_TOL, first_contact_energy
    from rbadv.rigid.restitution import calibrate_contact, knob_params

    scene = _spinning_box_scene()
    rec = first_contact_energy(simulate(engine, scene, knob_params(engine, 0.0)), scene.bodies, scene.gravity)
    assert rec["physical"] is False and max(rec["energy_gain"], rec["energy_gain_run"]) > 0.05
    cal = calibrate_contact(engine, 1.0, scene, normal=[0, 0, 1])
    assert cal.status in ("out_of_reach", "energy_limited"), cal
    assert 0.0 < cal.x < 1.0  # neither extreme
    assert cal.energy["physical"] is True and cal.energy["energy_gain_run"] <= ENERGY_GAIN_TOL
    assert "gains" in cal.note and "\n" not in cal.note and engine in cal.note
    again = first_contact_energy(simulate(engine, scene, cal.params), scene.bodies, scene.gravity)
    assert again["physical"] is True
    # one setting a step of x_tol more elastic still gains energy: the closest safe setting was taken
    worse = first_contact_energy(simulate(engine, scene, knob_params(engine, max(cal.x - 2e-3, 0.0))),
                                 scene.bodies, scene.gravity)
    assert worse["physical"] is False


def test_mujoco_frictionless_box_impact_keeps_the_tangential_velocity():
    """A 642-vertex ball strikes a box face obliquely with friction 0: the tangential velocity
    is kept (to 1e-3 m/s; measured 7e-5) and no velocity along the face appears. MuJoCo 4.0.1's native CCD
    (``native_ccd=True``) gives this ball vx -3.516 -> -3.056 m/s and vz 0 -> -0.33 m/s (the full
    basketball's 3.8 deg off the backboard); libccd's, the default, does not."""
    ico = trimesh.creation.icosphere(subdivisions=3, radius=BALL_R)
    b = RigidBody("ball", ico.vertices, ico.faces, BALL_MASS, np.zeros(3), 0.4 * BALL_MASS * BALL_R**2 * np.eye(3),
                  position=[0, -0.2, 3.0], lin_vel=[-3.516, 3.516, 0.0])
    sc = RigidScene([b], [Box([0.0, 0.025, 3.0], [1.83, 0.05, 1.07])], dt=0.01, substeps=100, duration=0.15,
                    friction=0.0, gravity=[0, 0, 0])
    v = simulate("mujoco", sc, MujocoContactParams(damping=173.0))["ball"].lin_vel[-1]
    assert v[1] < -3.0  # it bounced off the face
    assert abs(v[0] + 3.516) < 1e-3 and abs(v[2]) < 1e-3
