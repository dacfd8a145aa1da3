"""The attack: a run's config (``config``), the problem it optimises (``problem``: action -> field
-> moment projection -> simulation -> ``objective``), one attempt's score (``attempt``), the
optimiser (``optimiser``), the run with its checkpoints (``run``), its files (``outputs``) and the
command-line options (``options``). Names are imported on first use (the problem imports the
simulator)."""
from __future__ import annotations

import importlib

PUBLIC = {"AttackConfig": "config", "ProblemConfig": "config", "AttackProblem": "problem", "Attempt": "attempt",
          "Objective": "objective", "Adam": "optimiser", "run_attack": "run"}
__all__ = sorted(PUBLIC)


def __getattr__(name: str):
    if name in PUBLIC:
        return getattr(importlib.import_module(f"rbadv.attack.{PUBLIC[name]}"), name)
    raise AttributeError(f"module 'rbadv.attack' has no attribute {name!r}")
