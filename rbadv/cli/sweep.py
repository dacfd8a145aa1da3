"""``rbadv sweep SPEC.toml [--out DIR] [--address ADDR] [--resume DIR] [--max-concurrent N] [--storage URI]``.

Runs every point of the spec's grid as one Ray Tune trial of ``rbadv attack`` (``rbadv.sweep``):
locally by default (Ray on this machine, one trial per core, one thread per trial), or on the
Ray cluster at ``--address``. Writes ``DIR/sweep.json``, ``DIR/sweep.csv``, ``DIR/runs/<trial>/``
(each trial's attack run folder) and PNGs; a progress line per finished trial on stderr.
Exit codes: 0 all finished, 1 some trial failed (retried once), 2 a bad spec or option, 130
interrupted (continue with ``--resume DIR``). See docs/sweeps.md.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path


def add_arguments(p):
    p.add_argument("spec", nargs="?", type=Path, default=None,
                   help="sweep spec (TOML: [base], [axes], [random], [sweep]); optional with --resume")
    p.add_argument("--out", type=Path, default=None,
                   help="sweep folder (default logs/sweep-<[sweep] name or spec file name>-<time>); must not exist")
    p.add_argument("--resume", type=Path, default=None, metavar="DIR",
                   help="continue the interrupted sweep in DIR (finished trials are kept, not re-run)")
    p.add_argument("--retry-failed", action="store_true", help="with --resume: run the failed trials again too")
    p.add_argument("--address", default=None,
                   help="Ray cluster to run on, from one of its nodes (auto, HOST:6379; default: start Ray here)")
    p.add_argument("--storage", default=None, metavar="URI",
                   help="Ray Tune storage for the trials' results (default: DIR/tune; on a multi-node cluster a"
                        " path every node shares or a URI such as s3://bucket/prefix)")
    p.add_argument("--max-concurrent", type=int, default=None, metavar="N",
                   help="run at most N trials at once (default: as many as the CPUs allow)")


def run(args) -> int:
    from rbadv.sweep import SpecError, load_spec, run_sweep

    def fail(msg: str) -> int:
        print(msg if msg.startswith("rbadv: ") else f"rbadv: sweep: {msg}", file=sys.stderr)
        return 2

    if args.max_concurrent is not None and args.max_concurrent < 1:
        return fail(f"--max-concurrent: got {args.max_concurrent} (allowed: an integer >= 1)")
    if args.resume is None and args.spec is None:
        return fail("spec: required (a sweep TOML; or --resume DIR)")
    if args.resume is not None and args.out is not None:
        return fail("--out: not with --resume (the sweep continues in its own folder)")
    if args.retry_failed and args.resume is None:
        return fail("--retry-failed: only with --resume")
    try:
        spec = load_spec(args.spec) if args.spec is not None else None
    except SpecError as e:
        return fail(str(e))
    if args.resume is None and args.out is None:
        label = spec.settings.get("name") or args.spec.stem
        args.out = Path("logs") / f"sweep-{label}-{time.strftime('%Y%m%d-%H%M%S')}"
    out = args.resume or args.out
    try:
        res = run_sweep(spec, out, resume=args.resume is not None, address=args.address,
                        max_concurrent=args.max_concurrent, storage=args.storage, retry_failed=args.retry_failed)
    except (ValueError, RuntimeError) as e:
        return fail(str(e))
    if res.interrupted:
        print(f"rbadv: sweep interrupted; continue with: rbadv sweep --resume {res.out}", file=sys.stderr)
        return 130
    return 1 if res.failed else 0
