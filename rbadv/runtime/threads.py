"""Thread policy: how many threads torch, OpenMP and the BLAS libraries may use in this process.

Without one, every library starts a thread per core: torch's intra-op pool, OpenMP (torch's
libgomp, which CHOLMOD's supernodal factorisation shares), OpenBLAS (numpy's copy and the system
one CHOLMOD loads) and ipctk's TBB pool (CCD and broad phase). Two jobs on two cores then run
four-plus busy threads each, several times slower (docs/threads.md).
:func:`apply_thread_policy` picks one count N and applies it everywhere: the
``OMP_NUM_THREADS`` variable (read by OpenMP runtimes loaded later, and by child processes),
``OMP_WAIT_POLICY=PASSIVE`` and ``OPENBLAS_THREAD_TIMEOUT=4``
unless set (spinning OpenMP and OpenBLAS threads hold cores their partners need), ``threadpoolctl`` for the libraries
already loaded, ``torch.set_num_threads`` and, while torch still allows it, its inter-op pool,
``ipctk.set_num_threads`` (TBB reads no variable; threadpoolctl does not see it) and
``numba.set_num_threads`` (the elastic kernel's parallel pass, ``nh_kernels``).

The BLAS libraries (numpy's OpenBLAS and CHOLMOD's; ``OPENBLAS_NUM_THREADS``/``MKL_NUM_THREADS``
for those loaded later) get 1 thread whatever N is (``RBADV_BLAS_THREADS`` sets another count). Their
thread count changes CHOLMOD's factors and numpy's dot products above 10k entries in round-off, and
with them a run's results, while a second thread buys a factorisation little at the scenes' sizes.
With BLAS on one thread an evaluation gives the same objective and gradient at any N
(docs/threads.md).

N, first match wins: the ``threads`` argument (``rbadv --threads N``), ``$RBADV_THREADS``, the
CPUs Ray assigned to this process's task (a sweep trial: 1 by default), else the cores this
process may run on (``os.sched_getaffinity``) divided by the number of concurrent jobs it knows
of: ``$RBADV_JOBS`` or the rbadv commands running now under this user (each holds a lock file in
:func:`jobs_dir` while it runs), whichever is larger. See docs/threads.md.
"""
from __future__ import annotations

import atexit
import fcntl
import math
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

ENV_THREADS = "RBADV_THREADS"
"""environment variable: threads per process (overrides the default, not ``--threads``)"""
ENV_JOBS = "RBADV_JOBS"
"""environment variable: how many jobs share this process's cores (the default divides by it)"""
ENV_JOBS_DIR = "RBADV_JOBS_DIR"
"""environment variable: folder of the running jobs' lock files (default: a per-user temp folder)"""
ENV_BLAS_THREADS = "RBADV_BLAS_THREADS"
ENV_IPCTK_THREADS = "RBADV_IPCTK_THREADS"
"""ipctk's TBB count: 1 unless this says otherwise (more threads change the bat's gradient in its
last bits, from run to run: docs/threads.md)"""
"""environment variable: threads of the BLAS libraries (default 1, whatever N is)"""
LIBRARY_VARS = ("OMP_NUM_THREADS",)
"""variables the OpenMP runtimes read when they load (set to N)"""
BLAS_VARS = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""variables the BLAS libraries read when they load (set to the BLAS count)"""
WAIT_POLICY = ("OMP_WAIT_POLICY", "PASSIVE")
"""set unless the user set it: idle OpenMP threads sleep instead of spinning (docs/threads.md)"""
BLAS_TIMEOUT = ("OPENBLAS_THREAD_TIMEOUT", "4")
"""set unless the user set it: an idle OpenBLAS thread yields for 2^4 cycles, not 2^28 (its
default, ~0.1 s of ``sched_yield`` after every call), before it sleeps (docs/threads.md)"""

_registered: Path | None = None
_lock_fd: int | None = None


@dataclass
class ThreadPolicy:
    """What :func:`apply_thread_policy` chose and what the libraries report afterwards."""

    threads: int
    source: str
    """"argument", "RBADV_THREADS", "ray", or "cores/jobs" (the default)"""
    cores: int
    """CPUs this process may run on"""
    jobs: int
    """concurrent jobs the default divided by (1 where another source decided)"""
    blas_threads: int = 1
    """the BLAS libraries' count: 1 unless ``RBADV_BLAS_THREADS`` says otherwise"""
    wait_policy: str = ""
    """OMP_WAIT_POLICY in effect for an OpenMP runtime loaded after the call"""
    torch_threads: int | None = None
    torch_interop_threads: int | None = None
    interop_set: bool = False
    """False when torch had already started its inter-op pool (it can be set only once, early)"""
    ipctk_threads: int | None = None
    """ipctk's TBB limit: 1 unless ``RBADV_IPCTK_THREADS`` says otherwise (None: ipctk not installed,
    or not imported by a light process)"""
    numba_threads: int | None = None
    """numba's threads for the calling thread (None: not imported by a light process)"""
    libraries: list = field(default_factory=list)
    """threadpoolctl's view after the limit: [(internal_api, num_threads, filepath)]; empty if
    threadpoolctl is not installed"""

    def line(self) -> str:
        return (f"threads: {self.threads} ({self.source}; {self.cores} cores, {self.jobs} job"
                f"{'s' if self.jobs != 1 else ''})")


def available_cores() -> int:
    """CPUs this process may run on (its affinity mask: a cgroup/taskset/SLURM limit shows here)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - platforms without affinity
        return max(1, os.cpu_count() or 1)


def _positive_int(value, what: str) -> int:
    try:
        n = int(str(value).strip())
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{what}: got {value!r} (allowed: an integer >= 1)")
    return n


def ray_task_cpus() -> int | None:
    """CPUs Ray assigned to the task or actor running in this process (a Tune trial), or None
    outside a Ray worker. Does not import Ray."""
    ray = sys.modules.get("ray")
    if ray is None or not ray.is_initialized():
        return None
    try:
        ctx = ray.get_runtime_context()
        if ctx.worker.mode != ray._private.worker.WORKER_MODE:
            return None
        cpus = ctx.get_assigned_resources().get("CPU")
    except Exception:  # noqa: BLE001 - a Ray without these internals: no opinion
        return None
    return max(1, math.floor(cpus)) if cpus else 1


def jobs_dir() -> Path:
    """Folder of the lock files of running rbadv commands (one per process, this user)."""
    d = os.environ.get(ENV_JOBS_DIR)
    if d:
        return Path(d)
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    return Path(tempfile.gettempdir()) / f"rbadv-jobs-{uid}"


def running_jobs() -> int:
    """Live rbadv commands holding a lock in :func:`jobs_dir` (this process included if registered).

    A lock file whose lock can be taken belongs to a process that has ended: it is removed."""
    d = jobs_dir()
    if not d.is_dir():
        return 0
    n = 0
    for p in d.glob("*.lock"):
        if _registered is not None and p == _registered:
            n += 1
            continue
        try:
            fd = os.open(p, os.O_RDWR)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            n += 1  # held: that job runs
        else:
            p.unlink(missing_ok=True)  # stale: its process is gone
        finally:
            os.close(fd)
    return n


def register_job() -> Path:
    """Hold a lock file in :func:`jobs_dir` for this process's lifetime (idempotent): other rbadv
    commands started meanwhile count this one when they divide the cores."""
    global _registered, _lock_fd
    if _registered is not None:
        return _registered
    d = jobs_dir()
    d.mkdir(parents=True, exist_ok=True)
    p = d / f"{os.getpid()}.lock"
    fd = os.open(p, os.O_RDWR | os.O_CREAT, 0o600)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    _registered, _lock_fd = p, fd

    def _release(path=p, fd=fd):
        path.unlink(missing_ok=True)
        os.close(fd)

    atexit.register(_release)
    return p


def resolve_threads(threads: int | None = None) -> tuple[int, str, int, int]:
    """(N, source, cores, jobs) by the rule in the module docstring; raises ValueError on a bad
    value (``RBADV_THREADS=0``)."""
    cores = available_cores()
    if threads is not None:
        return _positive_int(threads, "--threads"), "argument", cores, 1
    env = os.environ.get(ENV_THREADS)
    if env not in (None, ""):
        return _positive_int(env, ENV_THREADS), ENV_THREADS, cores, 1
    ray_cpus = ray_task_cpus()
    if ray_cpus is not None:
        return ray_cpus, "ray", cores, 1
    jobs = running_jobs()
    envj = os.environ.get(ENV_JOBS)
    if envj not in (None, ""):
        jobs = max(jobs, _positive_int(envj, ENV_JOBS))
    jobs = max(jobs, 1)
    return max(1, cores // jobs), "cores/jobs", cores, jobs


def apply_thread_policy(threads: int | None = None, *, register: bool = False, import_torch: bool = True,
                        verbose: bool = False) -> ThreadPolicy:
    """Choose N (:func:`resolve_threads`) and apply it to torch, OpenMP and BLAS in this process.

    ``register``: first hold this process's lock file (:func:`register_job`), so it counts itself
    and later jobs count it (the CLI does this; a Ray trial does not). ``import_torch=False``: a
    process that may never need torch (``rbadv sweep``'s driver) imports neither torch (seconds:
    docs/threads.md) nor ipctk; if torch loads later its intra-op pool reads ``OMP_NUM_THREADS`` (its inter-op
    pool keeps its default). Safe to call again: the intra-op and BLAS limits follow each call; torch's inter-op
    pool keeps its first size."""
    if register:
        try:
            register_job()
        except OSError:  # a read-only temp dir: the policy still works without the registry
            pass
    n, source, cores, jobs = resolve_threads(threads)
    blas = os.environ.get(ENV_BLAS_THREADS)
    blas_n = 1 if blas in (None, "") else _positive_int(blas, ENV_BLAS_THREADS)
    ipc = os.environ.get(ENV_IPCTK_THREADS)
    ipctk_n = 1 if ipc in (None, "") else _positive_int(ipc, ENV_IPCTK_THREADS)
    for var in LIBRARY_VARS:
        os.environ[var] = str(n)
    for var in BLAS_VARS:
        os.environ[var] = str(blas_n)
    os.environ.setdefault(*WAIT_POLICY)  # read when libgomp loads (with torch): later has no effect
    os.environ.setdefault(*BLAS_TIMEOUT)  # read when an OpenBLAS loads (CHOLMOD's: with sksparse)
    pol = ThreadPolicy(threads=n, source=source, cores=cores, jobs=jobs, blas_threads=blas_n,
                       wait_policy=os.environ[WAIT_POLICY[0]])
    import numpy  # noqa: F401 - loads numpy's OpenBLAS, which ignores OPENBLAS_NUM_THREADS: the limit reaches it

    try:
        from threadpoolctl import threadpool_info, threadpool_limits

        threadpool_limits(limits={"openmp": n, "blas": blas_n})
        pol.libraries = [(i.get("internal_api"), i.get("num_threads"), i.get("filepath")) for i in threadpool_info()]
    except ImportError:
        pass
    if import_torch or "ipctk" in sys.modules:
        try:
            import ipctk

            ipctk.set_num_threads(ipctk_n)
            pol.ipctk_threads = ipctk.get_num_threads()
        except (ImportError, AttributeError):
            pass
    if import_torch or "numba" in sys.modules:
        try:
            import numba

            numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
            pol.numba_threads = numba.get_num_threads()
        except ImportError:
            pass
    if not import_torch and "torch" not in sys.modules:
        if verbose:
            print(f"rbadv: {pol.line()}", file=sys.stderr)
        return pol
    import torch

    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(n)
        pol.interop_set = True
    except RuntimeError:  # the inter-op pool has started (or was set before): it keeps its size
        pass
    pol.torch_threads = torch.get_num_threads()
    pol.torch_interop_threads = torch.get_num_interop_threads()
    if verbose:
        print(f"rbadv: {pol.line()}", file=sys.stderr)
    return pol


def library_threads() -> list[tuple[str, int, str]]:
    """threadpoolctl's (internal_api, num_threads, filepath) per loaded BLAS/OpenMP library."""
    from threadpoolctl import threadpool_info

    return [(i.get("internal_api"), i.get("num_threads"), i.get("filepath")) for i in threadpool_info()]
