"""The attack: a run's config (``config``), the problem it optimises (``problem``: action -> field
-> moment projection -> simulation -> ``objective``), one attempt's score (``attempt``), the
optimiser (``optimiser``), the run with its checkpoints (``run``) and its files (``outputs``).
Imported on use: ``from rbadv.attack.problem import AttackProblem``."""
