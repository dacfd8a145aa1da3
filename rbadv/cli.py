"""Command line: ``rbadv <command> ...``.

Each command lives in ``rbadv/commands/<name>.py`` with ``add_arguments(parser)`` and
``run(args) -> int``; they are imported lazily so ``rbadv --help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = {
    "simulate": "run a scene stage with the FEM simulator",
    "moments": "print a material field's ten moments against the reference's",
    "evaluate": "run a scene's demo in MuJoCo, PyBullet and the FEM and compare",
    "attack": "optimise an adversarial material field",
    "attack-default": "the README's main job: a small attack end to end",
    "replay": "read a .rrd or .mcap log back",
    "drop": "simulate a sphere dropped on a plane (smoke test of the simulator)",
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="rbadv", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    argv = sys.argv[1:] if argv is None else list(argv)
    for name, help_ in COMMANDS.items():
        p = sub.add_parser(name, help=help_)
        if argv and argv[0] == name:
            mod = importlib.import_module(f"rbadv.commands.{name.replace('-', '_')}")
            mod.add_arguments(p)
    args = parser.parse_args(argv)
    mod = importlib.import_module(f"rbadv.commands.{args.command.replace('-', '_')}")
    return int(mod.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
