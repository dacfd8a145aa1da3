"""Run a :class:`~rbadv.rigid.spec.RigidScene` in PyBullet (3.2.7), DIRECT mode.

Mapping (checked in tests/rigid/test_rigid.py):

- every call opens its own DIRECT client (so several simulations can run side by side) and
  closes it; nothing is loaded from files except a convex decomposition (a temporary OBJ
  with one object per part, a unique name per call: PyBullet caches meshes by file name,
  and parses OBJ vertices as float32).
- a dynamic body is a single-link multibody whose *link frame* is the mesh frame and whose
  *inertial frame* is the principal frame at the com: ``baseInertialFramePosition = com``,
  ``baseInertialFrameOrientation`` = principal axes (eigh, det +1), then
  ``changeDynamics(localInertiaDiagonal=eigvals)`` (a later ``changeDynamics(mass=...)``
  would recompute the diagonal from the shape). ``createMultiBody(basePosition,
  baseOrientation)`` places the link frame, but ``getBasePositionAndOrientation``,
  ``resetBasePositionAndOrientation`` and ``get/resetBaseVelocity`` all refer to the
  inertial frame (com, principal axes); trajectories undo the principal rotation.
- collision shapes are convex hulls (``GEOM_MESH`` from vertices only; a mesh given
  indices is a concave trimesh, which only works for static objects),
  ``collisionMargin=0``; linear/angular damping (0.04 by default!) set to 0; sleeping off.
- planes are ``GEOM_PLANE`` with the normal in the shape (a plane shape on a rotated base
  let bodies through), boxes ``GEOM_BOX``, the torus a ring of capsules (at most 16 per
  ``createCollisionShapeArray``: more were dropped silently) or a static concave triangle
  mesh, a static mesh a concave trimesh.
- a kinematic body is a heavy body (gravity cancelled by an external force) whose pose and
  velocity are reset to the prescribed motion before every engine step.
- restitution and friction combine as products in Bullet: every object gets the square root
  of the scene's value.
- contact: ``contactSlop = 0`` (Bullet's 1e-5 m slop took up to 1e-5/h m/s off a rebound),
  a tiny ``contactBreakingThreshold`` (see :class:`PybulletContactParams`), ``contactERP``
  0 by default (the multibody solver has no split impulse). Rotation is integrated to first
  order (L drifts by O(h) per second; docs/reliability.md §5); the com is exact
  semi-implicit Euler: x(t) = x0 + v0 t + ½ g t² + ½ g h t.
"""
from __future__ import annotations

import os
import tempfile

import numpy as np

from rbadv.runtime.errors import SimulationError
from rbadv.rigid.kinematics import (
    principal_frame,
    quat_conjugate,
    quat_continuous,
    quat_from_matrix,
    quat_multiply,
    quat_z_to,
)
from rbadv.rigid.engines import params_or_default
from rbadv.rigid.pybullet_params import PybulletContactParams
from rbadv.rigid.spec import Box, KinematicBody, Plane, RigidScene, StaticMesh, Torus
from rbadv.recording.trajectory import RigidTrajectory

_GROUP_DYN, _GROUP_STATIC = 1, 2
_MAX_COMPOUND = 16
# btMultiBody clamps every coordinate velocity (base included) to 100 (m/s, rad/s) by default;
# lifted far above any scene's speed (docs/reliability.md §5)
_MAX_SPEED = 1.0e6


def _xyzw(q_wxyz) -> list[float]:
    q = np.asarray(q_wxyz, dtype=np.float64)
    return [float(q[1]), float(q[2]), float(q[3]), float(q[0])]


def _wxyz(q_xyzw) -> np.ndarray:
    return np.array([q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]], dtype=np.float64)


class _Session:
    """One DIRECT client and the temporary folder for its mesh files."""

    def __init__(self):
        import pybullet

        self.p = pybullet
        self.cid = pybullet.connect(pybullet.DIRECT)
        if self.cid < 0:
            raise SimulationError("pybullet: could not open a DIRECT client")
        self.tmp = tempfile.TemporaryDirectory(prefix="rbadv_pybullet_")
        self.nfiles = 0

    def close(self):
        try:
            self.p.disconnect(physicsClientId=self.cid)
        finally:
            self.tmp.cleanup()

    def convex_shape(self, parts: tuple[np.ndarray, ...], offset: np.ndarray) -> int:
        """Collision shape: hull of each vertex set (k, 3) shifted by ``offset`` (3,)."""
        p = self.p
        if len(parts) == 1:
            sid = p.createCollisionShape(
                p.GEOM_MESH, vertices=(parts[0] + offset).tolist(), physicsClientId=self.cid
            )
        else:
            # one OBJ object per part: PyBullet builds a compound of their convex hulls
            self.nfiles += 1
            path = os.path.join(self.tmp.name, f"parts_{os.getpid()}_{id(self)}_{self.nfiles}.obj")
            with open(path, "w") as fh:
                base = 1
                for k, pv in enumerate(parts):
                    fh.write(f"o part{k}\n")
                    for v in (pv + offset).tolist():  # (PyBullet parses these as float32)
                        fh.write(f"v {v[0]!r} {v[1]!r} {v[2]!r}\n")
                    # faces of the part's hull are not needed: a triangle fan over all
                    # vertices keeps the loader happy; the hull is taken of the vertices
                    for i in range(1, len(pv) - 1):
                        fh.write(f"f {base} {base + i} {base + i + 1}\n")
                    base += len(pv)
            sid = p.createCollisionShape(p.GEOM_MESH, fileName=path, physicsClientId=self.cid)
        if sid < 0:
            raise SimulationError("pybullet: createCollisionShape failed for a convex mesh")
        return sid


def _configure(sess: _Session, body: int, mu_obj: float, e_obj: float, params: PybulletContactParams,
               group: int, mask: int) -> None:
    p = sess.p
    kw = dict(
        lateralFriction=mu_obj,
        spinningFriction=0.0,
        rollingFriction=0.0,
        restitution=e_obj,
        linearDamping=0.0,
        angularDamping=0.0,
        collisionMargin=0.0,
        activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
        frictionAnchor=0,
        maxJointVelocity=_MAX_SPEED,
    )
    if params.contact_stiffness is not None:
        kw.update(contactStiffness=params.contact_stiffness, contactDamping=params.contact_damping)
    p.changeDynamics(body, -1, physicsClientId=sess.cid, **kw)
    p.setCollisionFilterGroupMask(body, -1, group, mask, physicsClientId=sess.cid)


def _build(sess: _Session, scene: RigidScene, params: PybulletContactParams):
    p, cid = sess.p, sess.cid
    p.resetSimulation(physicsClientId=cid)
    p.setGravity(*map(float, scene.gravity), physicsClientId=cid)
    p.setPhysicsEngineParameter(
        fixedTimeStep=scene.step,
        numSubSteps=0,
        numSolverIterations=params.solver_iterations,
        useSplitImpulse=0,  # the multibody solver ignores it
        restitutionVelocityThreshold=params.restitution_velocity_threshold,
        contactBreakingThreshold=params.contact_breaking_threshold,
        contactSlop=0.0,
        contactERP=params.erp,
        erp=params.erp,
        enableConeFriction=1,
        deterministicOverlappingPairs=1,
        solverResidualThreshold=1e-12,
        physicsClientId=cid,
    )
    mu_obj = float(np.sqrt(scene.friction))
    e_obj = float(np.sqrt(params.restitution))
    dyn = []
    for body in scene.bodies:
        w, R = principal_frame(body.inertia)
        q_pr = quat_from_matrix(R)
        sid = sess.convex_shape(body.collision_parts(), np.zeros(3))
        bid = p.createMultiBody(
            baseMass=body.mass,
            baseCollisionShapeIndex=sid,
            basePosition=body.position.tolist(),
            baseOrientation=_xyzw(body.quat),
            baseInertialFramePosition=body.com.tolist(),
            baseInertialFrameOrientation=_xyzw(q_pr),
            physicsClientId=cid,
        )
        if bid < 0:
            raise SimulationError(f"pybullet: createMultiBody failed for {body.name}")
        p.changeDynamics(bid, -1, localInertiaDiagonal=w.tolist(), physicsClientId=cid)
        _configure(sess, bid, mu_obj, e_obj, params, _GROUP_DYN, _GROUP_DYN | _GROUP_STATIC)
        p.resetBaseVelocity(bid, body.lin_vel.tolist(), body.ang_vel.tolist(), physicsClientId=cid)
        dyn.append((bid, q_pr))

    ident = np.array([1.0, 0.0, 0.0, 0.0])

    def static(shape: int, pos, quat_wxyz) -> None:
        if shape < 0:
            raise SimulationError("pybullet: createCollisionShape failed for an obstacle")
        bid = p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=shape,
            basePosition=[float(x) for x in pos],
            baseOrientation=_xyzw(quat_wxyz),
            physicsClientId=cid,
        )
        _configure(sess, bid, mu_obj, e_obj, params, _GROUP_STATIC, _GROUP_DYN)

    kin = []
    for ob in scene.obstacles:
        if isinstance(ob, Plane):
            # the normal goes into the shape: a GEOM_PLANE on a rotated base missed contacts
            sid = p.createCollisionShape(p.GEOM_PLANE, planeNormal=ob.normal.tolist(), physicsClientId=cid)
            static(sid, ob.point, ident)
        elif isinstance(ob, Box):
            sid = p.createCollisionShape(
                p.GEOM_BOX, halfExtents=ob.half_extents.tolist(), physicsClientId=cid
            )
            static(sid, ob.center, ob.quat)
        elif isinstance(ob, Torus):
            if params.torus_mode == "capsules":
                pts = ob.centerline(params.torus_segments)
                n = len(pts)
                # createCollisionShapeArray silently drops shapes beyond 16 (pybullet's
                # MAX_COMPOUND_COLLISION_SHAPES): one static body per 16 capsules
                for start in range(0, n, _MAX_COMPOUND):
                    types, radii, lengths, fpos, forn = [], [], [], [], []
                    for k in range(start, min(start + _MAX_COMPOUND, n)):
                        a, b = pts[k], pts[(k + 1) % n]
                        d = b - a
                        types.append(p.GEOM_CAPSULE)
                        radii.append(ob.minor_radius)
                        lengths.append(float(np.linalg.norm(d)))
                        fpos.append((0.5 * (a + b)).tolist())
                        forn.append(_xyzw(quat_z_to(d / np.linalg.norm(d))))
                    sid = p.createCollisionShapeArray(
                        shapeTypes=types,
                        radii=radii,
                        lengths=lengths,
                        collisionFramePositions=fpos,
                        collisionFrameOrientations=forn,
                        physicsClientId=cid,
                    )
                    static(sid, np.zeros(3), ident)
            else:
                V, F = ob.triangle_mesh(params.torus_segments, params.torus_tube_segments)
                sid = p.createCollisionShape(
                    p.GEOM_MESH, vertices=V.tolist(), indices=F.ravel().tolist(),
                    flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=cid,
                )
                static(sid, np.zeros(3), ident)
        elif isinstance(ob, StaticMesh):
            sid = p.createCollisionShape(
                p.GEOM_MESH, vertices=ob.vertices.tolist(), indices=ob.faces.ravel().tolist(),
                flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=cid,
            )
            static(sid, np.zeros(3), ident)
        elif isinstance(ob, KinematicBody):
            o, q, v, w = ob.motion.frame_state(0.0)
            sid = sess.convex_shape(ob.collision_parts(), ob.motion.mesh_offset)
            M = params.kinematic_mass
            bid = p.createMultiBody(
                baseMass=M,
                baseCollisionShapeIndex=sid,
                basePosition=o.tolist(),
                baseOrientation=_xyzw(q),
                    physicsClientId=cid,
            )
            p.changeDynamics(bid, -1, localInertiaDiagonal=[M, M, M], physicsClientId=cid)
            _configure(sess, bid, mu_obj, e_obj, params, _GROUP_STATIC, _GROUP_DYN)
            kin.append((ob, bid))
        else:  # pragma: no cover - RigidScene validates types
            raise ValueError(f"obstacles: unsupported type {type(ob).__name__}")
    return dyn, kin


def _drive(sess: _Session, kin, t: float, gravity: np.ndarray, mass: float) -> None:
    p, cid = sess.p, sess.cid
    for ob, bid in kin:
        o, q, v, w = ob.motion.frame_state(t)
        p.resetBasePositionAndOrientation(bid, o.tolist(), _xyzw(q), physicsClientId=cid)
        p.resetBaseVelocity(bid, v.tolist(), w.tolist(), physicsClientId=cid)
        p.applyExternalForce(bid, -1, (-mass * gravity).tolist(), o.tolist(), p.WORLD_FRAME,
                             physicsClientId=cid)


def simulate_pybullet(
    scene: RigidScene, params: PybulletContactParams | None = None
) -> dict[str, RigidTrajectory]:
    """Simulate ``scene`` in PyBullet; one :class:`RigidTrajectory` per dynamic body, sampled
    exactly at ``scene.sample_times`` (engine step dt/substeps)."""
    params = params_or_default(PybulletContactParams, params)
    sess = _Session()
    try:
        p, cid = sess.p, sess.cid
        dyn, kin = _build(sess, scene, params)
        steps = scene.sample_steps()
        S, nb = len(steps), len(scene.bodies)
        pos = np.empty((S, nb, 3))
        orn = np.empty((S, nb, 4))
        lin = np.empty((S, nb, 3))
        ang = np.empty((S, nb, 3))
        h = scene.step
        k = 0
        for s, target in enumerate(steps):
            while k < target:
                if kin:
                    _drive(sess, kin, k * h, scene.gravity, params.kinematic_mass)
                p.stepSimulation(physicsClientId=cid)
                k += 1
            for bi, (bid, _) in enumerate(dyn):
                x, q = p.getBasePositionAndOrientation(bid, physicsClientId=cid)
                v, w = p.getBaseVelocity(bid, physicsClientId=cid)
                pos[s, bi], orn[s, bi], lin[s, bi], ang[s, bi] = x, _wxyz(q), v, w
            if not (np.isfinite(pos[s]).all() and np.isfinite(lin[s]).all() and np.isfinite(ang[s]).all()):
                raise SimulationError(f"pybullet: non-finite state at t = {scene.sample_times[s]} s")
    finally:
        sess.close()
    out = {}
    times = scene.sample_times.copy()
    for bi, (body, (_, q_pr)) in enumerate(zip(scene.bodies, dyn)):
        # inertial-frame orientation = mesh-frame orientation ⊗ principal rotation
        q_mesh = quat_continuous(quat_multiply(orn[:, bi], quat_conjugate(q_pr)))
        out[body.name] = RigidTrajectory(
            times=times,
            com=pos[:, bi].copy(),
            quat=q_mesh,
            lin_vel=lin[:, bi].copy(),
            ang_vel=ang[:, bi].copy(),
            name=body.name,
            source="pybullet",
        )
    return out


def dynamics_info(scene: RigidScene, params: PybulletContactParams | None = None) -> list[dict]:
    """What PyBullet holds for each dynamic body after building ``scene`` (for checks):
    mass, local inertia diagonal, inertial-frame position and orientation (w,x,y,z),
    collision margin, restitution, lateral friction, and the initial base pose/velocity."""
    params = params or PybulletContactParams()
    sess = _Session()
    try:
        p, cid = sess.p, sess.cid
        dyn, _ = _build(sess, scene, params)
        out = []
        for bid, _ in dyn:
            info = p.getDynamicsInfo(bid, -1, physicsClientId=cid)
            x, q = p.getBasePositionAndOrientation(bid, physicsClientId=cid)
            v, w = p.getBaseVelocity(bid, physicsClientId=cid)
            out.append(
                dict(
                    mass=info[0],
                    lateral_friction=info[1],
                    inertia_diagonal=np.array(info[2]),
                    inertial_pos=np.array(info[3]),
                    inertial_quat=_wxyz(info[4]),
                    restitution=info[5],
                    collision_margin=info[11],
                    base_position=np.array(x),
                    base_quat=_wxyz(q),
                    base_lin_vel=np.array(v),
                    base_ang_vel=np.array(w),
                )
            )
        return out
    finally:
        sess.close()
