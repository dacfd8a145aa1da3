"""Issue 17: the sphere drop side by side with published simulators (torch-diffsim, NVIDIA Newton, Genesis).

    python scripts/bench_peers.py --json logs/peers/peers.json --peer-python /work/peers-venv/bin/python
                                  [--peers torch_diffsim,newton,genesis] [--tets 300] [--reference-dt 2e-6]
                                  [--reuse-reference OLD.json] [--max-wall 420] [--quick]

The case is ``scripts/bench_tradeoff.py``'s drop: a sphere r = 0.121 m (rbadv's ~300-tet mesh from
``rbadv.sim.drop.sphere_mesh``), E = 6.5e10 Pa, nu = 0.3, rho = 2500 kg/m^3, lowest point 2 cm above
the plane z = 0, every vertex moving down at 5 m/s, gravity -9.8 m/s^2, no friction, 0.25 s. The
converged answer is the explicit peer (``rbadv.bench.explicit_peer``: symplectic Euler, same mesh, stable
Neo-Hookean, lumped mass, penalty plane 1e9 N/m) at its finest step. Every simulator gets the same vertices and
tets (exported as .npz and .vtu beside the JSON), the same material (Lame pair passed so that the small-
strain E and nu are the case's, whatever internal mapping the peer's energy uses), the same initial
state. Each peer runs in a subprocess of ``--peer-python`` (a separate venv: the peers must not
pollute the project's), at the settings its documentation or shipped examples use, and at the
settings that this stiff case needs (stated per row). Figures per run: wall time of the stepping loop
(set-up and kernel compilation excluded, reported apart), final centre of mass and its distance to the
converged one, the normal restitution (largest CoM rebound speed / 5 m/s), and, where the peer has
gradients, the cost of one. rbadv runs through its public API (``rbadv.sim.drop.drop_simulator`` and
``SimOptions``, whatever its defaults are today) in this process.

Writes the JSON (``peers.<name>.{version, settings, wall_s, com_error_m, restitution, gradient_s}``,
``rbadv.{...}`` likewise, plus per-peer time to reach 1 cm and 3 cm and its ratio to rbadv's) and a PNG
(com error vs wall time per simulator) beside it. A run longer than ``--max-wall`` seconds is stopped and
reported as incomplete with the simulated time it reached and the projected wall time of the whole run.
The machine this ran on was shared: wall times are only comparable within one run of this script.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

CASE = dict(radius=0.121, E=6.5e10, nu=0.3, rho=2500.0, height=0.02, speed=5.0, duration=0.25,
            gravity=-9.8)
TOLS = (0.01, 0.03)
SAMPLE_DT = 2e-5  # [s] CoM sampling for the restitution and the trajectory plot


# ----------------------------------------------------------------------------------------------
# the workers' helpers, self-contained (numpy only): they run in the peer venv's interpreter, without rbadv
# ----------------------------------------------------------------------------------------------
def lame(E, nu):
    return E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))


def smith_pair(E, nu):
    """(mu, lam) to give Smith et al. 2018's stable Neo-Hookean (alpha = 1 + 3 mu / 4 lam, log(Ic + 1)
    term) the small-strain Lame pair of (E, nu): mu = 4/3 mu_L, lam = lam_L + 5/6 mu_L (their eq. 13)."""
    mu, lam = lame(E, nu)
    return 4.0 / 3.0 * mu, lam + 5.0 / 6.0 * mu


def e_nu_from_lame(mu, lam):
    return mu * (3 * lam + 2 * mu) / (lam + mu), lam / (2 * (lam + mu))


def lumped_masses(V, T, rho):
    d = np.einsum("ij,ij->i", V[T[:, 1]] - V[T[:, 0]], np.cross(V[T[:, 2]] - V[T[:, 0]], V[T[:, 3]] - V[T[:, 0]]))
    m = np.zeros(len(V))
    np.add.at(m, T.reshape(-1), np.repeat(rho * np.abs(d) / 6.0 / 4.0, 4))
    return m


class Recorder:
    """CoM samples, the largest CoM rebound speed, a wall-time budget, progress lines on stderr."""

    def __init__(self, masses, duration, max_wall, label):
        self.m = np.asarray(masses, float)
        self.duration, self.max_wall, self.label = duration, max_wall, label
        self.t_next, self.t_print, self.samples, self.vz_max = 0.0, 0.0, [], -np.inf
        self.t0 = None

    def start(self):
        self.t0 = time.perf_counter()

    def wall(self):
        return time.perf_counter() - self.t0

    def due(self, t):
        return t >= self.t_next - 1e-12

    def add(self, t, q, v):
        """q, v (N, 3) z-up numpy; returns False when the wall budget is spent or the state is not finite."""
        c = self.m @ q / self.m.sum()
        vc = self.m @ v / self.m.sum()
        self.samples.append([t, *c.tolist(), *vc.tolist()])
        self.vz_max = max(self.vz_max, float(vc[2]))
        self.t_next = t + SAMPLE_DT
        if not np.isfinite(c).all() or np.abs(c).max() > 1e3:  # NaN, or blown up (a finite 1e100 too)
            return False
        w = self.wall()
        if w >= self.t_print:
            print(f"[{self.label}] t = {t:.4f} / {self.duration} s, wall {w:.1f} s, com z {c[2]:.4f} m",
                  file=sys.stderr, flush=True)
            self.t_print = w + 15.0
        return w < self.max_wall

    def result(self, t, q, v, **extra):
        wall = self.wall()
        c = self.m @ q / self.m.sum()
        vc = self.m @ v / self.m.sum()
        out = dict(wall_s=wall, t_reached=t, final_com=c.tolist(), final_vel=vc.tolist(),
                   restitution=self.vz_max / CASE["speed"], com_path=self.samples[:: max(1, len(self.samples) // 400)],
                   min_z=float(np.min(q[:, 2])))
        if not np.isfinite(q).all() or not np.isfinite(c).all() or np.abs(c).max() > 1e3:
            out["failed"] = f"diverged: non-finite or |com| > 1 km at t = {t:.5g} s"
        elif t < self.duration - 1e-9:
            out["incomplete"] = (f"stopped at t = {t:.5g} s of {self.duration} s after {wall:.0f} s "
                                 f"(--max-wall {self.max_wall:g} s)")
            out["projected_wall_s"] = wall * self.duration / max(t, 1e-12)
        out.update(extra)
        return out


# y-up peers: rotate the z-up case by -90 deg about x: (x, y, z) -> (x, z, -y), det +1
R_ZUP_TO_YUP = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])


# ----------------------------------------------------------------------------------------------
# workers (run with --worker NAME in the peer venv)
# ----------------------------------------------------------------------------------------------
def worker_torch_diffsim(V, T, s, max_wall):
    import torch

    import diffsim
    from diffsim import IPCImplicitEulerSolver, SemiImplicitSolver, Simulator, StableNeoHookean, TetrahedralMesh

    torch.set_num_threads(1)
    R = R_ZUP_TO_YUP
    t_setup = time.perf_counter()
    mesh = TetrahedralMesh(torch.tensor(V @ R.T, dtype=torch.float64), torch.tensor(T, dtype=torch.long))
    E = torch.tensor(CASE["E"], dtype=torch.float64, requires_grad=bool(s.get("gradient")))
    material = StableNeoHookean(E if s.get("gradient") else CASE["E"], CASE["nu"])  # Smith's remap inside
    if s["solver"] == "SemiImplicitSolver":
        solver = SemiImplicitSolver(dt=s["dt"], gravity=CASE["gravity"], **s.get("kwargs", {}))
    else:
        solver = IPCImplicitEulerSolver(dt=s["dt"], gravity=CASE["gravity"], ground_height=0.0, **s.get("kwargs", {}))
    sim = Simulator(mesh, material, solver, density=CASE["rho"])
    sim.velocities[:, 1] = -CASE["speed"]
    rec = Recorder(sim.masses.numpy(), CASE["duration"], max_wall, f"torch-diffsim {s['label']}")
    steps = int(round(CASE["duration"] / s["dt"]))
    setup_s = time.perf_counter() - t_setup
    newton_its = 0
    x, v = sim.positions, sim.velocities
    if s.get("gradient"):
        x = x.detach().clone()
    rec.start()
    rec.add(0.0, (x.detach().numpy() @ R), (v.detach().numpy() @ R))
    t = 0.0
    err = None
    for k in range(steps):
        try:
            if s.get("gradient"):
                x, v = solver.step(mesh, material, x, v, sim.masses)
            else:
                sim.step()
                x, v = sim.positions, sim.velocities
        except Exception as e:  # noqa: BLE001 - the peer's own failure is the measurement
            err = f"{type(e).__name__}: {e} (step {k}, t = {t:.5g} s)"
            break
        t = (k + 1) * s["dt"]
        if getattr(solver, "last_diagnostics", None):
            newton_its += solver.last_diagnostics.get("iterations", 0)
        if rec.due(t) or k == steps - 1:
            if not rec.add(t, x.detach().numpy() @ R, v.detach().numpy() @ R):
                break
    out = rec.result(t, x.detach().numpy() @ R, v.detach().numpy() @ R, setup_s=setup_s, steps=steps,
                     version=diffsim.__version__, dtype="float64")
    if newton_its:
        out["newton_iterations"] = newton_its
    if err:
        out["failed"] = err
        out.pop("incomplete", None)
        out.pop("projected_wall_s", None)
    if s.get("gradient") and "failed" not in out and "incomplete" not in out:
        m = sim.masses
        loss = (m * (x @ torch.tensor(R, dtype=torch.float64))[:, 2]).sum() / m.sum()  # final com z
        t0 = time.perf_counter()
        loss.backward()
        out["gradient_s"] = time.perf_counter() - t0
        out["gradient"] = dict(of="final com z [m]", wrt="E [Pa] (scalar)", value=float(E.grad),
                               forward_s=out["wall_s"], backward_s=out["gradient_s"])
    return out


def worker_newton(V, T, s, max_wall):
    import warp as wp

    wp.config.quiet = True
    import newton

    wp.set_device("cpu")
    t_setup = time.perf_counter()
    E, nu = CASE["E"], CASE["nu"]
    # SolverSemiImplicit's tet kernel is Smith's energy on the raw (k_mu, k_lambda); SolverVBD maps
    # Lame -> NH itself (mu_NH = mu, lambda_NH = lambda + mu): pass what gives the case's E, nu
    kmu, klam = smith_pair(E, nu) if s["solver"] == "SolverSemiImplicit" else lame(E, nu)
    c = s["contact"]
    b = newton.ModelBuilder()
    b.add_ground_plane(cfg=newton.ModelBuilder.ShapeConfig(ke=c["ke"], kd=c["kd"], kf=c.get("kf", 0.0), mu=c["mu"]))
    b.add_soft_mesh(pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0,
                    vel=wp.vec3(0.0, 0.0, -CASE["speed"]), vertices=[wp.vec3(*p) for p in V],
                    indices=T.reshape(-1).tolist(), density=CASE["rho"], k_mu=kmu, k_lambda=klam,
                    k_damp=s.get("k_damp", 0.0), particle_radius=s.get("particle_radius", 1e-3))
    if s["solver"] == "SolverVBD":
        b.color()
    grad = bool(s.get("gradient"))
    model = b.finalize(device="cpu", requires_grad=grad)
    model.soft_contact_ke, model.soft_contact_kd = c["ke"], c["kd"]
    model.soft_contact_kf, model.soft_contact_mu = c.get("kf", 0.0), c["mu"]
    if s["solver"] == "SolverSemiImplicit":
        solver = newton.solvers.SolverSemiImplicit(model)
    else:
        solver = newton.solvers.SolverVBD(model, iterations=s["iterations"], particle_enable_self_contact=False)
    pipe = newton.CollisionPipeline(model, requires_grad=grad) if grad else newton.CollisionPipeline(model)
    ctrl = model.control()
    dt = s["dt"]
    steps = int(round(CASE["duration"] / dt))
    # warm-up step on throw-away states: compiles the kernels outside the timed loop
    w0, w1 = model.state(), model.state()
    wc = pipe.contacts()
    tc = time.perf_counter()
    pipe.collide(w0, wc)
    solver.step(w0, w1, ctrl, wc, dt)
    compile_s = time.perf_counter() - tc
    m = model.particle_mass.numpy().astype(float)
    rec = Recorder(m, CASE["duration"], max_wall, f"newton {s['label']}")
    setup_s = time.perf_counter() - t_setup
    out_extra = dict(setup_s=setup_s, first_step_compile_s=compile_s, steps=steps, version=newton.__version__,
                     warp_version=wp.__version__, dtype=str(model.particle_q.dtype.__name__) + " (warp float32)")
    if grad:
        # wp.Tape through the first `window` steps (the impact), as newton's diffsim examples do
        n = int(round(s["gradient_window_s"] / dt))
        states = [model.state(requires_grad=True) for _ in range(n + 1)]
        loss = wp.zeros(1, dtype=float, requires_grad=True)

        @wp.kernel
        def com_z(q: wp.array(dtype=wp.vec3), mass: wp.array(dtype=float), total: float,
                  out: wp.array(dtype=float)):
            i = wp.tid()
            wp.atomic_add(out, 0, q[i][2] * mass[i] / total)

        tape = wp.Tape()
        rec.start()
        with tape:
            for k in range(n):
                states[k].clear_forces()
                ck = pipe.contacts()
                pipe.collide(states[k], ck)
                solver.step(states[k], states[k + 1], ctrl, ck, dt)
            wp.launch(com_z, dim=model.particle_count, inputs=(states[-1].particle_q, model.particle_mass,
                                                                float(m.sum())), outputs=(loss,))
        fwd = rec.wall()
        t0 = time.perf_counter()
        tape.backward(loss)
        bwd = time.perf_counter() - t0
        g = states[0].particle_qd.grad.numpy()
        return dict(gradient_s=bwd, gradient=dict(of=f"com z after {n} steps ({n * dt:g} s, through the impact)",
                                                  wrt="initial particle velocities", forward_s=fwd, backward_s=bwd,
                                                  window_steps=n, grad_norm=float(np.linalg.norm(g)),
                                                  grad_finite=bool(np.isfinite(g).all())), **out_extra)
    s0, s1 = model.state(), model.state()
    contacts = pipe.contacts()
    rec.start()
    rec.add(0.0, s0.particle_q.numpy().astype(float), s0.particle_qd.numpy().astype(float))
    t = 0.0
    for k in range(steps):
        s0.clear_forces()
        pipe.collide(s0, contacts)
        solver.step(s0, s1, ctrl, contacts, dt)
        s0, s1 = s1, s0
        t = (k + 1) * dt
        if rec.due(t) or k == steps - 1:
            if not rec.add(t, s0.particle_q.numpy().astype(float), s0.particle_qd.numpy().astype(float)):
                break
    return rec.result(t, s0.particle_q.numpy().astype(float), s0.particle_qd.numpy().astype(float), **out_extra)


def worker_genesis(V, T, s, max_wall):
    import tempfile

    import genesis as gs

    t_setup = time.perf_counter()
    gs.init(backend=gs.cpu, precision="64", logging_level="warning")
    import genesis.engine.entities.fem_entity as fe
    import trimesh

    # the exact tet mesh: Genesis tetrahedralises a surface file with TetGen (and splits tets with four
    # surface vertices); hand it ours instead, through the two functions its FEM entity calls
    fe.eu.mesh_to_elements = lambda mesh, tet_cfg=None: (V.copy(), T.astype(np.int64))
    fe.eu.split_all_surface_tets = lambda v, e: (v, e)
    f = np.sort(np.concatenate([T[:, [0, 1, 2]], T[:, [0, 1, 3]], T[:, [0, 2, 3]], T[:, [1, 2, 3]]]), 1)
    u, cnt = np.unique(f, axis=0, return_counts=True)
    tm = trimesh.Trimesh(V, u[cnt == 1], process=False)
    tm.fix_normals()
    surf = Path(tempfile.mkdtemp()) / "sphere_surface.obj"
    tm.export(surf)
    dt = s["dt"]
    fem_kw = dict(s.get("fem_options", {}))
    kw = {}
    if fem_kw.get("use_implicit_solver"):
        kw["coupler_options"] = gs.options.SAPCouplerOptions(**s.get("sap_options", {}))
    scene = gs.Scene(sim_options=gs.options.SimOptions(dt=dt, substeps=s.get("substeps", 1),
                                                       gravity=(0.0, 0.0, CASE["gravity"]), floor_height=0.0),
                     fem_options=gs.options.FEMOptions(**fem_kw), show_viewer=False, **kw)
    model = s["model"]
    # Genesis's Elastic takes (E, nu) and uses the raw Lame pair: Smith's energy ("stable_neohookean") needs
    # the remapped pair to reproduce the case's small-strain E, nu; the linear / corotated ones do not
    E, nu = (e_nu_from_lame(*smith_pair(CASE["E"], CASE["nu"])) if model == "stable_neohookean"
             else (CASE["E"], CASE["nu"]))
    ent = scene.add_entity(morph=gs.morphs.Mesh(file=str(surf), pos=(0.0, 0.0, 0.0)),
                           material=gs.materials.FEM.Elastic(E=E, nu=nu, rho=CASE["rho"], model=model))
    scene.build()
    if ent.n_vertices != len(V) or ent.n_elements != len(T):
        raise RuntimeError(f"Genesis built {ent.n_vertices} vertices / {ent.n_elements} tets, not {len(V)} / {len(T)}")
    ent.set_velocity(np.tile([0.0, 0.0, -CASE["speed"]], (len(V), 1)))

    def state():
        st = ent.get_state()
        return (np.asarray(st.pos.cpu().numpy(), float).reshape(-1, 3),
                np.asarray(st.vel.cpu().numpy(), float).reshape(-1, 3))

    q0, _ = state()
    if np.abs(q0 - V).max() > 1e-9:
        raise RuntimeError(f"Genesis moved the rest vertices by {np.abs(q0 - V).max():.3g} m")
    m = lumped_masses(V, T, CASE["rho"])
    steps = int(round(CASE["duration"] / dt))
    rec = Recorder(m, CASE["duration"], max_wall, f"genesis {s['label']}")
    setup_s = time.perf_counter() - t_setup
    # the first step compiles the kernels: time it apart and count it in the simulated time
    tc = time.perf_counter()
    scene.step()
    compile_s = time.perf_counter() - tc
    rec.start()
    q, v = state()
    rec.add(dt, q, v)
    t = dt
    for k in range(1, steps):
        scene.step()
        t = (k + 1) * dt
        if rec.due(t) or k == steps - 1:
            q, v = state()
            if not rec.add(t, q, v):
                break
    q, v = state()
    return rec.result(t, q, v, setup_s=setup_s, first_step_s=compile_s, steps=steps, version=gs.__version__,
                      dtype="float64 (gs.init precision='64')", passed_E_nu=[E, nu],
                      note="wall_s excludes the first step (kernel compilation), which is simulated")


WORKERS = dict(torch_diffsim=worker_torch_diffsim, newton=worker_newton, genesis=worker_genesis)


def worker_main(args) -> int:
    d = np.load(args.mesh)
    V, T = np.asarray(d["vertices"], float), np.asarray(d["tets"], np.int64)
    s = json.loads(args.settings)
    CASE["duration"] = float(s.get("duration", CASE["duration"]))
    try:
        out = WORKERS[args.worker](V, T, s, args.max_wall)
    except Exception as e:  # noqa: BLE001 - reported as the row's outcome
        import traceback

        traceback.print_exc()
        out = dict(failed=f"{type(e).__name__}: {e}")
    print("RESULT " + json.dumps(out, default=float), flush=True)
    return 0


# ----------------------------------------------------------------------------------------------
# the settings each peer runs at (documented ones first, then what this stiff case needs)
# ----------------------------------------------------------------------------------------------
def peer_settings(quick: bool) -> dict:
    ds = [
        dict(label="README quick start: SemiImplicitSolver dt 2e-3, damping 0.996, substeps 6",
             solver="SemiImplicitSolver", dt=2e-3, kwargs=dict(damping=0.996, substeps=6),
             source="torch-diffsim README 'Quick start: suspend a soft bunny' (soft E = 2e5 Pa)"),
        dict(label="SemiImplicitSolver dt 2e-6, damping 1 (explicit below the CFL limit)",
             solver="SemiImplicitSolver", dt=2e-6, kwargs=dict(damping=1.0, substeps=1),
             source="solver.py docstring (symplectic Euler; damping 1 = none); dt set by the CFL limit of 65 GPa"),
        dict(label="IPCImplicitEulerSolver dt 1e-2, defaults (newton_tolerance 1e-8)",
             solver="IPCImplicitEulerSolver", dt=1e-2, kwargs={},
             source="ipc.py IPCImplicitEulerSolver defaults (dt 0.01, dhat 0.01, barrier_stiffness 1e5)"),
        dict(label="IPCImplicitEulerSolver dt 1e-2, newton_tolerance 1e-5",
             solver="IPCImplicitEulerSolver", dt=1e-2, kwargs=dict(newton_tolerance=1e-5),
             source="defaults but newton_tolerance 1e-5 (1e-8 fails the line search on this stiff body)"),
        dict(label="IPCImplicitEulerSolver dt 1e-2, newton_tolerance 1e-5, gradient", gradient=True,
             solver="IPCImplicitEulerSolver", dt=1e-2, kwargs=dict(newton_tolerance=1e-5),
             source="as above; d(final com z)/dE through the IFT adjoint of every step"),
        dict(label="IPCImplicitEulerSolver dt 1e-3, newton_tolerance 1e-5",
             solver="IPCImplicitEulerSolver", dt=1e-3, kwargs=dict(newton_tolerance=1e-5),
             source="as above, 10x smaller step"),
    ]
    if not quick:
        ds.append(dict(label="SemiImplicitSolver dt 1e-6, damping 1", solver="SemiImplicitSolver", dt=1e-6,
                       kwargs=dict(damping=1.0, substeps=1), source="as dt 2e-6, halved (convergence check)"))
    matched = dict(ke=1e9, kd=0.0, mu=0.0)
    nw = [
        dict(label="SolverSemiImplicit dt 1/960 (diffsim_soft_body example), ShapeConfig defaults",
             solver="SolverSemiImplicit", dt=1 / 60 / 16, contact=dict(ke=2.5e3, kd=100.0, kf=1000.0, mu=1.0),
             source="examples/diffsim/example_diffsim_soft_body.py (fps 60, 16 substeps); ShapeConfig defaults"),
        dict(label="SolverVBD dt 1/600, 10 iterations (softbody_hanging example), contact ke 1e9",
             solver="SolverVBD", dt=1 / 600, iterations=10, contact=matched,
             source="examples/softbody/example_softbody_hanging.py (fps 60, 10 substeps, 10 iterations); "
                    "contact ke 1e9 N/m as the reference penalty (the example's 1e2 cannot hold 46 kg)"),
        dict(label="SolverVBD dt 1e-4, 10 iterations, contact ke 1e9", solver="SolverVBD", dt=1e-4,
             iterations=10, contact=matched, source="as above, smaller step"),
        dict(label="SolverSemiImplicit dt 2e-6, contact ke 1e9, kd 0, mu 0", solver="SolverSemiImplicit", dt=2e-6,
             contact=matched, source="explicit below the CFL limit; contact as the reference penalty"),
        dict(label="SolverSemiImplicit gradient (wp.Tape) over the first 5 ms, dt 2e-6", gradient=True,
             solver="SolverSemiImplicit", dt=2e-6, gradient_window_s=5e-3, contact=matched,
             source="wp.Tape as in examples/diffsim/*; window through the impact (full 0.25 s tape: 125k states)"),
    ]
    if not quick:
        nw.insert(3, dict(label="SolverVBD dt 1e-5, 10 iterations, contact ke 1e9", solver="SolverVBD", dt=1e-5,
                          iterations=10, contact=matched, source="as above, smaller step"))
    gn = [
        dict(label="explicit FEM dt 1e-3, stable_neohookean (FEMOptions defaults)", model="stable_neohookean",
             dt=1e-3, fem_options=dict(damping=0.0),
             source="FEMOptions docstring defaults (explicit, floor = FloorBoundary projection, restitution 0)"),
        dict(label="explicit FEM dt 2e-6, stable_neohookean", model="stable_neohookean", dt=2e-6,
             fem_options=dict(damping=0.0), source="the step the other explicit peers are stable at"),
        dict(label="explicit FEM dt 5e-7, stable_neohookean", model="stable_neohookean", dt=5e-7,
             fem_options=dict(damping=0.0), source="below Genesis's own stability limit (2e-6 diverged here)"),
        dict(label="implicit FEM dt 1e-2 + SAP coupler, linear_corotated", model="linear_corotated", dt=1e-2,
             fem_options=dict(use_implicit_solver=True, damping=0.0),
             source="FEMOptions(use_implicit_solver=True) docstring ('can be used with a large time step'); "
                    "SAPCouplerOptions defaults; stable_neohookean has no Hessian in 1.4.5"),
        dict(label="implicit FEM dt 1e-3 + SAP coupler, linear_corotated", model="linear_corotated", dt=1e-3,
             fem_options=dict(use_implicit_solver=True, damping=0.0), source="as above, smaller step"),
    ]
    return dict(torch_diffsim=ds, newton=nw, genesis=gn)


PEER_PACKAGES = dict(torch_diffsim="torch-diffsim", newton="newton", genesis="genesis-world")


def run_worker(peer_python: str, name: str, mesh: Path, s: dict, max_wall: float) -> dict:
    cmd = [peer_python, str(Path(__file__).resolve()), "--worker", name, "--mesh", str(mesh),
           "--settings", json.dumps(s), "--max-wall", str(max_wall)]
    if os.environ.get("BENCH_PEERS_TASKSET"):
        cmd = ["taskset", "-c", os.environ["BENCH_PEERS_TASKSET"]] + cmd
    t0 = time.perf_counter()
    tail = []
    try:
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore"))
        result = None
        for line in p.stdout:
            if line.startswith("RESULT "):
                result = json.loads(line[7:])
                continue
            tail.append(line.rstrip())
            tail = tail[-40:]
            if line.startswith("[") and "wall" in line and "t = " in line:
                print("   " + line.rstrip(), file=sys.stderr, flush=True)
        # the worker stops itself at max_wall; compile / set-up time is on top of it
        p.wait(timeout=max_wall + 900)
    except subprocess.TimeoutExpired:
        p.kill()
        result = None
    if result is None:
        result = dict(failed=f"worker gave no result (exit {p.returncode})")
    result["subprocess_s"] = time.perf_counter() - t0
    if "failed" in result:
        result["output_tail"] = [ln for ln in tail if "frontend_ir" not in ln][-15:]
    return result


def peer_version(peer_python: str, pkg: str):
    try:
        out = subprocess.run([peer_python, "-m", "pip", "show", pkg], capture_output=True, text=True, timeout=120)
        for ln in out.stdout.splitlines():
            if ln.startswith("Version:"):
                return ln.split(":", 1)[1].strip()
    except Exception:  # noqa: BLE001
        pass
    return None


# ----------------------------------------------------------------------------------------------
# rbadv and the reference (project venv)
# ----------------------------------------------------------------------------------------------
def rbadv_settings(quick: bool) -> list[dict]:
    """Overrides of rbadv's SimOptions; {} is the defaults as they are today."""
    rows = [dict(), dict(step_tol=1.6e-2), dict(step_tol=1e-3), dict(adaptive=False), dict(adaptive=False, h=1e-3)]
    if not quick:
        rows.append(dict(step_tol=2.5e-4))
    return rows


def run_rbadv(tets: int, overrides: dict, gradient: bool = False) -> dict:
    import dataclasses

    import torch

    from rbadv.runtime.errors import SimulationError
    from rbadv.scene.outcome import rigid_motion
    from rbadv.sim.drop import drop_simulator
    from rbadv.sim.model import SimOptions

    torch.set_num_threads(1)
    fields = {f.name for f in dataclasses.fields(SimOptions)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        return dict(failed=f"SimOptions has no {unknown} (rbadv changed)")
    opts = SimOptions(**overrides)
    sim = drop_simulator(radius=CASE["radius"], target_tets=tets, height=CASE["height"], speed=CASE["speed"],
                         E=CASE["E"], nu=CASE["nu"], rho=CASE["rho"], options=opts)
    steps = int(round(CASE["duration"] / opts.h))
    out = dict(options={k: getattr(opts, k) for k in sorted(fields)}, steps=steps, wall_s_taped=False)
    t0 = time.perf_counter()
    try:
        tr = sim.rollout(steps)
    except SimulationError as e:
        return dict(out, failed=str(e)[:300], wall_s=time.perf_counter() - t0)
    out["wall_s"] = time.perf_counter() - t0
    rm = rigid_motion(tr, 0)
    out.update(final_com=rm.com[-1].tolist(), final_vel=rm.lin_vel[-1].tolist(),
               restitution=float(rm.lin_vel[:, 2].max()) / CASE["speed"],
               newton_iterations=int(tr.diagnostics["newton_iterations"].sum()),
               com_path=[[float(t), *c.tolist()] for t, c in zip(_times(tr, opts.h), rm.com)][:: max(1, len(rm.com) // 400)])
    if gradient:
        from rbadv.sim.adjoint.rollout import differentiable_rollout
        from rbadv.sim.simulator import Material

        base = sim.material
        E = base.E.clone().requires_grad_(True)
        mat = Material(E, base.nu, base.rho, base.alpha)
        t0 = time.perf_counter()
        try:
            qs, _ = differentiable_rollout(sim, mat, steps)
        except Exception as e:  # noqa: BLE001
            out["gradient_failed"] = f"{type(e).__name__}: {e}"[:300]
            return out
        fwd = time.perf_counter() - t0
        loss = qs[-1][:, 2].mean()  # mean vertex height: a cost figure, any scalar of the final state does
        t0 = time.perf_counter()
        loss.backward()
        bwd = time.perf_counter() - t0
        out["gradient_s"] = bwd
        out["gradient"] = dict(of="mean final vertex z [m]", wrt="E per tet", differentiable_forward_s=fwd, backward_s=bwd,
                               grad_sum=float(E.grad.sum()))
    return out


def rbadv_group(quick: bool, no_gradient: bool, tets: int, ref: dict) -> dict:
    """rbadv's rows (:func:`rbadv_settings`, a gradient on the first two) and their summary."""
    import rbadv

    rows = []
    for i, ov in enumerate(rbadv_settings(quick)):
        label = "defaults" if not ov else ", ".join(f"{k}={v:g}" for k, v in ov.items())
        print(f"[rbadv] {label}", file=sys.stderr, flush=True)
        r = run_rbadv(tets, ov, gradient=(i in (0, 1) and not no_gradient))
        r["label"] = label
        rows.append(r)
        print(f"[rbadv] {label}: {r.get('wall_s', float('nan')):.2f} s, e = {r.get('restitution', float('nan')):.3f}"
              f" {r.get('failed', '')}", file=sys.stderr, flush=True)
    return dict(version=getattr(rbadv, "__version__", None), api="rbadv.sim.drop.drop_simulator + SimOptions",
                loadavg=os.getloadavg(), **summarise(rows, ref))


def _times(tr, h):
    t = getattr(tr, "times", None)
    return np.asarray(t, float) if t is not None else h * np.arange(len(tr.positions))


def reference(tets: int, dt: float) -> dict:
    import torch

    from rbadv.bench.explicit_peer import explicit_peer

    torch.set_num_threads(1)
    print(f"[reference] rbadv.bench.explicit_peer, dt = {dt:g} s ({int(round(CASE['duration'] / dt))} steps)",
          file=sys.stderr, flush=True)
    r = explicit_peer(tets, dt, duration=CASE["duration"])
    r["source"] = "rbadv.bench.explicit_peer (symplectic Euler, penalty plane 1e9 N/m)"
    return r


# ----------------------------------------------------------------------------------------------
# summary, JSON, plot
# ----------------------------------------------------------------------------------------------
def summarise(rows: list[dict], ref: dict) -> dict:
    for r in rows:
        if "final_com" in r and "failed" not in r and "incomplete" not in r:
            r["com_error_m"] = float(np.linalg.norm(np.subtract(r["final_com"], ref["final_com"])))
        else:
            r["com_error_m"] = None
    out = dict(settings=[r["label"] for r in rows], wall_s=[r.get("wall_s") for r in rows],
               com_error_m=[r["com_error_m"] for r in rows], restitution=[r.get("restitution") for r in rows])
    grads = [r for r in rows if r.get("gradient_s") is not None]
    out["gradient_s"] = grads[0]["gradient_s"] if grads else None
    if grads:
        out["gradient"] = dict(grads[0]["gradient"], settings=grads[0]["label"])
        out["gradients"] = [dict(r["gradient"], settings=r["label"], gradient_s=r["gradient_s"]) for r in grads]
    ttr = {}
    for tol in TOLS:
        # a peer's gradient row tapes its forward (its wall_s is not a plain run's); rbadv's rows time
        # the plain rollout first and the gradient after it
        ok = [r for r in rows if r["com_error_m"] is not None and r["com_error_m"] <= tol
              and not (r.get("gradient") and r.get("wall_s_taped", True))]
        if ok:
            best = min(ok, key=lambda r: r["wall_s"])
            ttr[f"{tol:g}"] = dict(wall_s=best["wall_s"], settings=best["label"], com_error_m=best["com_error_m"])
        else:
            done = [r for r in rows if r["com_error_m"] is not None]
            why = []
            if done:
                b = min(done, key=lambda r: r["com_error_m"])
                why.append(f"best completed run: {b['com_error_m']:.3g} m ({b['label']}, {b['wall_s']:.1f} s)")
            for r in rows:
                if r.get("failed"):
                    why.append(f"{r['label']}: failed: {r['failed'][:160]}")
                elif r.get("incomplete"):
                    why.append(f"{r['label']}: {r['incomplete']}, projected {r['projected_wall_s']:.0f} s")
            ttr[f"{tol:g}"] = dict(wall_s=None, reason="; ".join(why) or "no run")
    out["wall_s_to_com_error"] = ttr
    out["rows"] = rows
    return out


def plot(res: dict, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(13, 5))
    ref = res["reference"]
    groups = [("rbadv", res["rbadv"])] + list(res["peers"].items())
    markers = dict(rbadv="o", torch_diffsim="s", newton="^", genesis="D")
    for name, g in groups:
        rows = g.get("rows", [])
        pts = [(r["wall_s"], r["com_error_m"], r["label"]) for r in rows if r.get("com_error_m") is not None]
        line = None
        if pts:
            line, = ax[0].loglog([p[0] for p in pts], [max(p[1], 1e-6) for p in pts], markers.get(name, "o"),
                                 ls="none", ms=7, label=f"{name} {g.get('version') or ''}")
            for w, e, lab in pts:
                ax[0].annotate(lab.split(",")[0][:38], (w, max(e, 1e-6)), fontsize=5.5)
        inc = [r for r in rows if r.get("incomplete") and not r.get("failed")]
        for r in inc:  # incomplete: an arrow at its projected time, error unknown
            ax[0].axvline(r["projected_wall_s"], color=line.get_color() if line else "grey", ls=":", lw=0.8)
            ax[0].annotate(f"{name}: {r['label'][:30]} (projected, stopped)", (r["projected_wall_s"], 2e-3),
                           rotation=90, fontsize=5.5, va="bottom")
        for r in rows:
            if r.get("com_path") and "failed" not in r:
                cp = np.asarray(r["com_path"], float)
                ax[1].plot(cp[:, 0], cp[:, 3], lw=0.8, label=f"{name}: {r['label'][:40]}")
    for tol in TOLS:
        ax[0].axhline(tol, color="k", ls="--", lw=0.6)
    ax[0].set_xlabel(f"wall time of the {res['case']['duration']:g} s drop [s] ({res['machine']['cpus']}-core machine)")
    ax[0].set_ylabel(f"final CoM error vs converged explicit (dt {ref['dt']:g} s) [m]")
    ax[0].set_title("sphere drop: accuracy vs cost per simulator (dashed: 1 cm, 3 cm)")
    ax[0].legend(fontsize=7)
    ax[1].axhline(ref["final_com"][2], color="k", ls="--", lw=0.8, label="converged final CoM z")
    ax[1].set_xlabel("t [s]")
    ax[1].set_ylabel("CoM z [m]")
    ax[1].set_title("CoM height (clipped: blown-up runs leave the frame)")
    ax[1].set_ylim(-0.05, 1.5)
    ax[1].legend(fontsize=4.5, ncol=2, loc="upper left")
    fig.tight_layout()
    from rbadv.recording.atomic import savefig

    savefig(fig, path, dpi=110)
    plt.close(fig)


def write(res: dict, path: Path):
    from rbadv.recording.atomic import write_text

    clean = json.loads(json.dumps(res, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    write_text(path, json.dumps(clean, indent=1))
    plot(clean, path.with_suffix(".png"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=Path("logs/peers/peers.json"))
    ap.add_argument("--peer-python", default="/work/peers-venv/bin/python",
                    help="interpreter of the venv holding the peers (torch-diffsim, newton, genesis-world)")
    ap.add_argument("--peers", default="torch_diffsim,newton,genesis")
    ap.add_argument("--tets", type=int, default=300, help="target tet count of rbadv's sphere mesh")
    ap.add_argument("--reference-dt", type=float, default=2e-6,
                    help="step of the converged explicit reference (bench_tradeoff: 2e-6 and 1e-6 agree to 3e-6 m)")
    ap.add_argument("--reuse-reference", type=Path, help="take the reference from an earlier JSON of this script")
    ap.add_argument("--max-wall", type=float, default=420.0, help="per-run wall budget [s] of a peer's stepping loop")
    ap.add_argument("--quick", action="store_true", help="skip the slowest convergence rows")
    ap.add_argument("--no-rbadv-gradient", action="store_true")
    ap.add_argument("--duration", type=float, default=CASE["duration"],
                    help="simulated time [s] (0.25: the case; shorter only for smoke tests)")
    ap.add_argument("--merge", action="store_true",
                    help="keep --json's reference, rbadv rows and other peer rows; (re)run only the --peers rows "
                         "whose label contains --only, replacing the rows of the same label ('rbadv' among "
                         "--peers: all of rbadv's rows again, at today's SimOptions)")
    ap.add_argument("--resummarise", action="store_true",
                    help="recompute the summaries, ratios and the PNG of --json from its rows (no simulation)")
    ap.add_argument("--only", default="", help="run only settings whose label contains this (debugging)")
    # worker side
    ap.add_argument("--worker", choices=sorted(WORKERS))
    ap.add_argument("--mesh", type=Path)
    ap.add_argument("--settings")
    args = ap.parse_args(argv)
    if args.worker:
        return worker_main(args)
    names = [p for p in args.peers.split(",") if p]
    allowed = sorted(PEER_PACKAGES) + (["rbadv"] if args.merge else [])
    bad = [p for p in names if p not in allowed]
    if bad:
        hint = " ('rbadv' only with --merge: without it rbadv's rows always run)" if "rbadv" in bad else ""
        print(f"bench_peers.py: --peers: {', '.join(bad)} not a peer (allowed: {', '.join(allowed)}){hint}",
              file=sys.stderr)
        return 2

    if args.resummarise:
        res = json.loads(args.json.read_text())
        finish(res, [(n, g) for n, g in res["peers"].items()], args.json, resummarise=True)
        return 0
    if args.merge:
        res = json.loads(args.json.read_text())
        CASE["duration"] = res["case"]["duration"]
        mesh_npz = args.json.parent / "drop_mesh.npz"
        settings = peer_settings(False)
        res.setdefault("merged_runs", []).append(dict(command=" ".join([Path(sys.executable).name, *sys.argv]),
                                                      loadavg_start=os.getloadavg()))
        names = [p for p in args.peers.split(",") if p]
        if "rbadv" in names:  # rbadv's rows again, at today's defaults, against the stored reference and peers
            names.remove("rbadv")
            res["rbadv"] = dict(res["rbadv"], **rbadv_group(args.quick, args.no_rbadv_gradient, res["case"]["target_tets"],
                                                            res["reference"]))
            res["merged_runs"][-1]["rbadv_rerun"] = True
            finish(res, [], args.json)
        for name in names:
            g = res["peers"][name]
            for s in [s for s in settings[name] if args.only in s["label"]]:
                print(f"[{name} merge] {s['label']}", file=sys.stderr, flush=True)
                r = run_worker(args.peer_python, name, mesh_npz, dict(s, duration=CASE["duration"]), args.max_wall)
                r.update(label=s["label"], settings=s, merged_max_wall_s=args.max_wall)
                labels = [q["label"] for q in g["rows"]]
                if s["label"] in labels:
                    g["rows"][labels.index(s["label"])] = r
                else:
                    g["rows"].append(r)
                finish(res, [(name, g)], args.json)
        res["merged_runs"][-1]["loadavg_end"] = os.getloadavg()
        finish(res, [], args.json, resummarise=True)
        return 0
    CASE["duration"] = args.duration
    from rbadv.sim.drop import sphere_mesh

    out_dir = args.json.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    m = sphere_mesh(CASE["radius"], args.tets)
    V = m.vertices - [0.0, 0.0, m.vertices[:, 2].min() - CASE["height"]]
    T = np.asarray(m.tets, np.int64)
    mesh_npz = out_dir / "drop_mesh.npz"
    np.savez(mesh_npz, vertices=V, tets=T)
    try:
        import meshio

        meshio.write(out_dir / "drop_mesh.vtu", meshio.Mesh(V, [("tetra", T)]))
    except ImportError:
        pass
    res = dict(case=dict(CASE, tets=int(len(T)), vertices=int(len(V)), target_tets=args.tets,
                         mesh_files=[str(mesh_npz), str(out_dir / "drop_mesh.vtu")]),
               machine=dict(cpus=os.cpu_count(), loadavg_start=os.getloadavg(),
                            note="wall times compare only within one run of this script; loadavg_start/end give the load"),
               command=" ".join([Path(sys.executable).name, *sys.argv]), peers={})
    if args.reuse_reference:
        res["reference"] = json.loads(args.reuse_reference.read_text())["reference"]
        print(f"[reference] reused from {args.reuse_reference}", file=sys.stderr)
        same = (res["reference"].get("tets_target") == args.tets and res["reference"].get("duration") == CASE["duration"])
        if not same:
            raise SystemExit(f"--reuse-reference: {args.reuse_reference} is for another --tets or --duration")
    else:
        res["reference"] = dict(reference(args.tets, args.reference_dt), tets_target=args.tets,
                                duration=CASE["duration"])
        # kept apart too, so that a later run can --reuse-reference it even if this one stops early
        from rbadv.recording.atomic import write_text

        write_text(out_dir / "reference.json", json.dumps(dict(reference=res["reference"]), default=float, indent=1))
    ref = res["reference"]
    print(f"[reference] final com {np.round(ref['final_com'], 5)}, e = {ref['restitution']:.4f}, "
          f"{ref['wall_s']:.0f} s", file=sys.stderr)

    res["rbadv"] = rbadv_group(args.quick, args.no_rbadv_gradient, args.tets, ref)
    write(res, args.json)

    settings = peer_settings(args.quick)
    for name in [p for p in args.peers.split(",") if p]:
        ver = peer_version(args.peer_python, PEER_PACKAGES[name])
        rows = []
        if ver is None:
            rows.append(dict(label="install", failed=f"{PEER_PACKAGES[name]} not installed in {args.peer_python}"))
        todo = [s for s in settings[name] if args.only in s["label"]] if ver else []
        for k, s in enumerate(todo):
            print(f"[{name} {k + 1}/{len(todo)}] {s['label']}", file=sys.stderr, flush=True)
            r = run_worker(args.peer_python, name, mesh_npz, dict(s, duration=CASE["duration"]), args.max_wall)
            r.update(label=s["label"], settings=s)
            rows.append(r)
            print(f"[{name}] {s['label']}: wall {r.get('wall_s', float('nan')):.1f} s, "
                  f"e = {r.get('restitution', float('nan')):.3f}, "
                  f"{r.get('failed') or r.get('incomplete') or 'ok'}", file=sys.stderr, flush=True)
        res["peers"][name] = dict(version=ver, package=PEER_PACKAGES[name], python=args.peer_python, rows=rows)
        finish(res, [(name, res["peers"][name])], args.json)
    res["machine"]["loadavg_end"] = os.getloadavg()
    finish(res, [], args.json)
    print_table(res)
    return 0


def finish(res: dict, groups, path: Path, resummarise: bool = False):
    """(Re)compute the summaries of the named peer groups (and of rbadv when resummarising), the
    peer / rbadv wall-time ratios at each tolerance, and write the JSON and the PNG."""
    ref = res["reference"]
    if resummarise:
        res["rbadv"].update(summarise(res["rbadv"]["rows"], ref))
    for name, g in groups:
        g.update(summarise(g["rows"], ref))
        if not any(r.get("gradient_s") is not None for r in g["rows"]):
            g["gradient_s"] = None
            g["gradient_reason"] = "no gradient run succeeded or the peer's gradient path was not run"
    for name, g in res["peers"].items():
        ratio = {}
        for tol in TOLS:
            a = g["wall_s_to_com_error"][f"{tol:g}"].get("wall_s")
            b = res["rbadv"]["wall_s_to_com_error"][f"{tol:g}"].get("wall_s")
            ratio[f"{tol:g}"] = (a / b) if (a and b) else None
        g["peer_over_rbadv_wall_at_com_error"] = ratio
    write(res, path)
    if resummarise:
        print_table(res)


def print_table(res: dict):
    print("wrote the JSON and the PNG beside it", file=sys.stderr)
    for name, g in [("rbadv", res["rbadv"])] + list(res["peers"].items()):
        print(f"\n{name} {g.get('version')}: time to 1 cm / 3 cm: "
              f"{g['wall_s_to_com_error']['0.01'].get('wall_s')} / {g['wall_s_to_com_error']['0.03'].get('wall_s')}")
        for r in g["rows"]:
            print(f"  {r['label'][:70]:70s} {r.get('wall_s') or float('nan'):9.2f} s  "
                  f"err {r['com_error_m'] if r['com_error_m'] is not None else float('nan'):.3g} m  "
                  f"e {r.get('restitution') if r.get('restitution') is not None else float('nan'):.3f}  "
                  f"{(r.get('failed') or r.get('incomplete') or '')[:60]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
