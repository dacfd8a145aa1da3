"""The attack: a run's config (``config``), the problem it optimises (``problem``: action -> field
-> moment projection -> simulation -> ``objective``), one attempt's score (``attempt``), the
optimiser (``optimiser``), the run with its checkpoints (``run``), its files (``outputs``) and the
command-line options (``options``). Names are imported on first use (the problem imports the
simulator)."""
from __future__ import annotations

from rbadv.runtime.lazy import lazy_getattr

PUBLIC = {"AttackConfig": "config", "ProblemConfig": "config", "AttackProblem": "problem", "Attempt": "attempt",
          "Objective": "objective", "Adam": "optimiser", "run_attack": "run"}
__all__ = sorted(PUBLIC)

__getattr__ = lazy_getattr(__name__, PUBLIC)
