"""The thread policy (rbadv.runtime.threads): it takes effect in torch, OpenMP and every OpenBLAS loaded
(numpy's and the system one CHOLMOD loads, checked after a real factorisation; OpenBLAS on 1 thread
unless $RBADV_BLAS_THREADS), through the CLI's --threads and $RBADV_THREADS; the default divides the
cores among the running rbadv jobs; an evaluation is the same at 1 and 2 threads.

Each check that changes thread counts runs in a fresh interpreter (the test process keeps its own).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rbadv.runtime.threads import available_cores, resolve_threads, running_jobs
from tinyscene import write_tiny_scene

ROOT = Path(__file__).resolve().parents[2]

PROBE = r"""
import json, sys
import numpy as np, scipy.sparse as sp
{apply}
from sksparse.cholmod import cholesky  # loads the system OpenBLAS after the policy ran
A = sp.random(400, 400, density=0.01, random_state=0)
A = (A @ A.T + 10 * sp.identity(400)).tocsc()
cholesky(A)(np.ones(400))
import torch, threadpoolctl, ipctk, numba
import os
print(json.dumps(dict(torch=torch.get_num_threads(), interop=torch.get_num_interop_threads(), ipctk=ipctk.get_num_threads(),
                      numba=numba.get_num_threads(),
                      wait=os.environ.get("OMP_WAIT_POLICY"), blas_timeout=os.environ.get("OPENBLAS_THREAD_TIMEOUT"),
                      libs=[(i["internal_api"], i["num_threads"], i["filepath"]) for i in threadpoolctl.threadpool_info()])))
"""


def _probe(apply: str, env=None) -> dict:
    e = dict(os.environ, **(env or {}))
    for var in ("RBADV_THREADS", "RBADV_JOBS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                "OMP_WAIT_POLICY", "OPENBLAS_THREAD_TIMEOUT"):
        if var not in (env or {}):
            e.pop(var, None)
    r = subprocess.run([sys.executable, "-c", PROBE.format(apply=apply)], cwd=ROOT, env=e, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _assert_all(info: dict, n: int, blas: int = 1, ipctk: int = 1) -> None:
    assert info["torch"] == n and info["ipctk"] == ipctk and info["numba"] == n
    apis = {api for api, _, _ in info["libs"]}
    assert {"openblas", "openmp"} <= apis, info["libs"]
    assert any("libopenblasp" in path or "openblas-pthread" in path for _, _, path in info["libs"]), \
        "CHOLMOD's system OpenBLAS was not loaded: the check would prove nothing"
    assert sum("numpy" in path for _, _, path in info["libs"]) >= 1, "numpy's OpenBLAS is not in the check"
    assert all(k == (blas if api == "openblas" else n) for api, k, _ in info["libs"]), info["libs"]


def test_cli_flag_and_environment_variable(tmp_path):
    """``RBADV_THREADS=1 rbadv ...`` and ``rbadv --threads 1 ...`` (over RBADV_THREADS=2) reach torch's
    intra- and inter-op pools, ipctk's TBB, numba, OpenMP and every OpenBLAS, including the one CHOLMOD
    loads after the policy ran (1: this machine's default is its core count, so the check can fail); --threads 0 is
    refused with exit code 2."""
    if available_cores() < 2:
        pytest.skip("one core: the default is 1 thread too, the check would prove nothing")
    scene = write_tiny_scene(tmp_path)
    run = (f"from rbadv.cli.main import main; import contextlib, io\n"
           f"with contextlib.redirect_stdout(io.StringIO()): assert main({{args}} + ['moments', {scene!r}, '--json']) == 0")
    env = {"RBADV_JOBS_DIR": str(tmp_path / "jobs")}
    for args, extra in (("[]", {"RBADV_THREADS": "1"}), ("['--threads', '1']", {"RBADV_THREADS": "2"})):
        info = _probe(run.format(args=args), env=dict(env, **extra))
        _assert_all(info, 1)
        assert info["interop"] == 1 and info["wait"] == "PASSIVE" and info["blas_timeout"] == "4"
    r = subprocess.run([sys.executable, "-m", "rbadv.cli", "--threads", "0", "moments", scene], cwd=ROOT,
                       env=dict(os.environ, **env), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--threads: got 0 (allowed: an integer >= 1)" in r.stderr


def test_blas_runs_on_one_thread_unless_asked(tmp_path):
    """At N = 2 the OpenBLAS libraries (numpy's and CHOLMOD's) and ipctk's TBB stay on 1 thread while
    torch, numba and OpenMP get 2; RBADV_BLAS_THREADS=2 and RBADV_IPCTK_THREADS=2 give them 2;
    RBADV_BLAS_THREADS=0 is refused."""
    if available_cores() < 2:
        pytest.skip("one core: N would be 1 too, the check would prove nothing")
    env = {"RBADV_JOBS_DIR": str(tmp_path / "jobs")}
    apply = "from rbadv.runtime.threads import apply_thread_policy; apply_thread_policy(2)"
    _assert_all(_probe(apply, env=env), 2, blas=1)
    _assert_all(_probe(apply, env=dict(env, RBADV_BLAS_THREADS="2")), 2, blas=2)
    _assert_all(_probe(apply, env=dict(env, RBADV_IPCTK_THREADS="2")), 2, ipctk=2)
    r = subprocess.run([sys.executable, "-c", apply], cwd=ROOT, env=dict(os.environ, RBADV_BLAS_THREADS="0", **env),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "RBADV_BLAS_THREADS: got '0' (allowed: an integer >= 1)" in r.stderr


EVALUATE = r"""
import hashlib, json
from rbadv.runtime.threads import apply_thread_policy
apply_thread_policy({n})
from rbadv.attack.run import initial_field
from rbadv.attack.config import AttackConfig
from rbadv.attack.problem import AttackProblem
cfg = AttackConfig("ball", size="small", seed=0)
env = AttackProblem(cfg.scene, size="small")
ev = env.evaluate(initial_field(env, cfg), gradients=True)
print(json.dumps(dict(objective=float(ev.objective).hex(), gradient=hashlib.sha1(ev.gradient.copy().tobytes()).hexdigest(),
                      newton=int(ev.diagnostics["newton_iterations"]))))
"""


def test_an_evaluation_is_the_same_at_one_and_two_threads(tmp_path):
    """The small ball's objective and gradient (with its first impact) are bit for bit the same at
    1 and 2 threads: the BLAS libraries' count, the one that changed them in round-off, stays 1."""
    if available_cores() < 2:
        pytest.skip("one core: the check would prove nothing")
    out = []
    for n in (1, 2):
        r = subprocess.run([sys.executable, "-c", EVALUATE.format(n=n)], cwd=ROOT, capture_output=True, text=True,
                           timeout=600, env=dict(os.environ, RBADV_JOBS_DIR=str(tmp_path / "jobs")))
        assert r.returncode == 0, r.stderr[-2000:]
        out.append(json.loads(r.stdout.strip().splitlines()[-1]))
    assert out[0]["newton"] > 0
    assert out[0] == out[1], out


def test_default_divides_cores_among_running_jobs(tmp_path, monkeypatch):
    """Default: cores // jobs, jobs = the rbadv commands holding a lock (a dead one's lock is
    removed) or $RBADV_JOBS, whichever is larger; $RBADV_THREADS overrides; bad values raise."""
    monkeypatch.setenv("RBADV_JOBS_DIR", str(tmp_path))
    monkeypatch.delenv("RBADV_THREADS", raising=False)
    monkeypatch.delenv("RBADV_JOBS", raising=False)
    cores = available_cores()
    assert resolve_threads() == (cores, "cores/jobs", cores, 1)
    holder = subprocess.Popen([sys.executable, "-c", "import time; from rbadv.runtime.threads import register_job;"
                               " register_job(); print('ok', flush=True); time.sleep(60)"], cwd=ROOT,
                              env=dict(os.environ), stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "ok"
        (tmp_path / "999999999.lock").write_text("")  # a stale file: nobody holds its lock
        assert running_jobs() == 1
        assert not (tmp_path / "999999999.lock").exists()
        monkeypatch.setenv("RBADV_JOBS", "2")
        assert resolve_threads()[1:] == ("cores/jobs", cores, 2)
        assert resolve_threads()[0] == max(1, cores // 2)
    finally:
        holder.kill()
        holder.wait()
    time.sleep(0.05)
    monkeypatch.delenv("RBADV_JOBS")
    assert running_jobs() == 0  # the killed holder's lock was released with its process
    monkeypatch.setenv("RBADV_THREADS", "5")
    assert resolve_threads()[:2] == (5, "RBADV_THREADS")
    assert resolve_threads(2)[:2] == (2, "argument")
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv("RBADV_THREADS", bad)
        with pytest.raises(ValueError, match="RBADV_THREADS"):
            resolve_threads()


def test_without_torch_the_policy_leaves_it_unloaded_and_sets_the_variables(tmp_path):
    """import_torch=False (rbadv sweep's driver) does not import torch; torch loaded afterwards
    takes the count from OMP_NUM_THREADS."""
    code = ("import sys; from rbadv.runtime.threads import apply_thread_policy; apply_thread_policy(1, import_torch=False);"
            " loaded = 'torch' in sys.modules; import os, torch;"
            " print(loaded, os.environ['OMP_NUM_THREADS'], os.environ['OPENBLAS_NUM_THREADS'], torch.get_num_threads())")
    env = {k: v for k, v in os.environ.items() if k not in ("RBADV_THREADS", "OMP_NUM_THREADS")}
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=dict(env, RBADV_JOBS_DIR=str(tmp_path)),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["False", "1", "1", "1"]
