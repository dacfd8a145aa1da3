"""Command line: ``rbadv [--debug] <command> ...``.

Each command lives in ``rbadv/cli/<name>.py`` with ``add_arguments(parser)`` and
``run(args) -> int``; they are imported lazily so ``rbadv --help`` stays fast. ``--threads N``
(before or after the command word) sets the thread policy of ``rbadv.runtime.threads`` before the command
runs (default: ``$RBADV_THREADS``, else the cores divided among the running rbadv jobs).

A user's mistake is one line on stderr, ``rbadv: <file>: <key>: <what is wrong> (allowed: ...)``,
and exit code 2 (:func:`input_error_line` decides what counts: a ``SceneError``, a folder that
cannot be used, a missing or unreadable file, and a ``ValueError`` raised by rbadv's own checks);
a simulation that fails is one line and exit code 1. Anything else is a bug and keeps its
traceback; ``--debug`` (anywhere on the line, or ``RBADV_DEBUG=1``) shows the traceback always.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

COMMANDS = {
    "simulate": "run a scene stage with the FEM simulator",
    "moments": "print a material field's ten moments against the reference's",
    "evaluate": "run a scene's demo in MuJoCo, PyBullet and the FEM and compare",
    "attack": "optimise an adversarial material field",
    "attack-default": "the README's main job: a small attack end to end",
    "replay": "read a .rrd or .mcap log back",
    "drop": "simulate a sphere dropped on a plane (smoke test of the simulator)",
    "sweep": "run a grid of attacks as Ray Tune trials (here or on a Ray cluster)",
    "export": "an attack's field as an object you can make: a palette's parts (STL, 3MF) and a manifest",
    "scene": "write a new scene file for your own object (rbadv scene new drop --mesh FILE --out my.toml)",
}

_PACKAGE = Path(__file__).resolve().parents[1]


def _raised_in_rbadv(exc: BaseException) -> bool:
    """True when the innermost frame of ``exc``'s traceback is rbadv's own code (a check of ours
    that raised on purpose), not a library's (numpy, torch, ... : a bug of ours upstream)."""
    tb = exc.__traceback__
    last = None
    while tb is not None:
        last = tb
        tb = tb.tb_next
    if last is None:
        return False
    try:
        Path(last.tb_frame.f_code.co_filename).resolve().relative_to(_PACKAGE)
    except ValueError:
        return False
    return True


def input_error_line(exc: BaseException) -> tuple[str, int] | None:
    """(one line, exit code) for an error that is the user's to fix (or a failed simulation),
    None for anything else (a bug: it keeps its traceback)."""
    from rbadv.runtime.errors import SimulationError
    from rbadv.runtime.run_folder import RunFolderError
    from rbadv.scene.schema import SceneError

    if isinstance(exc, (SceneError, RunFolderError)):
        return str(exc), 2
    if isinstance(exc, SimulationError):
        return f"simulation failed: {exc} (nothing computed was lost; --debug for the traceback)", 1
    if isinstance(exc, (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)) and exc.filename:
        return f"{exc.filename}: {exc.strerror or exc}", 2
    if isinstance(exc, ValueError) and _raised_in_rbadv(exc):
        return str(exc), 2
    return None


NO_TORCH = {"sweep"}
"""commands whose own process does not use torch (the thread policy then does not import it)"""

THREADS_HELP = ("threads for torch, OpenMP and BLAS (default: $RBADV_THREADS, else this process's cores"
                " divided among the rbadv jobs running; rbadv.runtime.threads)")


def _command_name(argv: list[str]) -> str | None:
    """The command word: the first argument that is not the global ``--threads N``."""
    i = 0
    while i < len(argv):
        if argv[i] == "--threads":
            i += 2
        elif argv[i].startswith("--threads="):
            i += 1
        else:
            return argv[i]
    return None


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv or os.environ.get("RBADV_DEBUG", "") not in ("", "0")
    argv = [a for a in argv if a != "--debug"]
    parser = argparse.ArgumentParser(prog="rbadv", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show Python tracebacks, also for input errors")
    parser.add_argument("--threads", type=int, default=None, metavar="N", help=THREADS_HELP)
    sub = parser.add_subparsers(dest="command", required=True)
    command = _command_name(argv)
    for name, help_ in COMMANDS.items():
        p = sub.add_parser(name, help=help_)
        p.add_argument("--threads", type=int, default=argparse.SUPPRESS, metavar="N", help=THREADS_HELP)
        if command == name:
            mod = importlib.import_module(f"rbadv.cli.{name.replace('-', '_')}")
            mod.add_arguments(p)
    args = parser.parse_args(argv)
    from rbadv.runtime.threads import apply_thread_policy

    try:
        # before the command imports torch's users; the sweep's driver needs no torch (its trials do)
        apply_thread_policy(args.threads, register=True, import_torch=args.command not in NO_TORCH)
    except ValueError as e:
        parser.error(str(e))
    mod = importlib.import_module(f"rbadv.cli.{args.command.replace('-', '_')}")
    try:
        return int(mod.run(args) or 0)
    except Exception as exc:
        from rbadv.runtime.run_folder import abandon_unused

        abandon_unused()  # a folder claimed for this run and never written to is given back
        found = None if debug else input_error_line(exc)
        if found is None:
            raise
        line, code = found
        sys.stdout.flush()
        print(f"rbadv: {' '.join(line.split())}", file=sys.stderr)
        return code

