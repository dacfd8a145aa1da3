"""Hypothesis settings for the stability suite (tests/sim/test_stability.py).

Two profiles, picked by the environment variable ``RBADV_HYPOTHESIS_PROFILE``:

- ``default`` (variable unset or empty): few examples per property, derandomised
  (the same examples on every run, for CI), no example database, no deadline, Newton
  capped at ``DEFAULT_NEWTON_BUDGET`` iterations per step.
- ``thorough``: many more examples (``THOROUGH_FACTOR`` times each property's default
  count), random seeds (a failure prints its falsifying example and a
  ``@reproduce_failure`` blob), still no database and no deadline, the simulator's own
  Newton budget.

    RBADV_HYPOTHESIS_PROFILE=thorough .venv/bin/python -m pytest tests/sim/test_stability.py \
        --hypothesis-show-statistics

The profiles are applied per test (``stability_settings``), never loaded globally, so
other modules' hypothesis tests keep their own settings. (hypothesis' own
``--hypothesis-profile`` option cannot name them: it is read in ``pytest_configure``,
before test modules are imported, and tests/conftest.py is not ours to edit.)

"Derandomised" needs one more thing: hypothesis (6.13x on) mixes constants mined from every
local module in ``sys.modules`` into its draws, so the examples of a property depend on which
rbadv modules the tests before it have imported (docs/reliability.md#6-stability-suite).
``load_the_package`` imports all of rbadv first, so the pool, and the examples, are the same
alone and in the suite.
"""
from __future__ import annotations

import importlib
import os
import pkgutil

from hypothesis import HealthCheck, Phase, settings

PROFILE_VARIABLE = "RBADV_HYPOTHESIS_PROFILE"
PROFILES = ("default", "thorough")
THOROUGH_FACTOR = 12
"""examples in the thorough profile per example in the default one"""


def profile_name() -> str:
    """The selected profile ("default" or "thorough"); ValueError for anything else."""
    name = os.environ.get(PROFILE_VARIABLE, "").strip() or "default"
    if name not in PROFILES:
        raise ValueError(f"{PROFILE_VARIABLE}: {name!r} is not one of {PROFILES}")
    return name


DEFAULT_NEWTON_BUDGET = 60
"""Newton iterations per internal step in the default profile (the thorough one keeps
SimOptions' default): a solve needing more is retried by the simulator with half the step, and
the default run stays short"""


def load_the_package() -> None:
    """Import every module of rbadv (see the module docstring: hypothesis' constant pool)."""
    import rbadv

    for info in pkgutil.walk_packages(rbadv.__path__, "rbadv."):
        if not info.name.endswith(".__main__"):  # ``python -m`` entry points run on import
            importlib.import_module(info.name)


load_the_package()


def newton_options() -> dict:
    """SimOptions keywords of the profile's Newton budget ({} keeps the simulator default)."""
    return {} if profile_name() == "thorough" else dict(max_newton_iterations=DEFAULT_NEWTON_BUDGET)


def stability_settings(max_examples: int) -> settings:
    """Settings for one property: ``max_examples`` in the default profile, that times
    ``THOROUGH_FACTOR`` in the thorough one."""
    thorough = profile_name() == "thorough"
    return settings(
        max_examples=max_examples * (THOROUGH_FACTOR if thorough else 1),
        deadline=None,
        derandomize=not thorough,
        # no shrinking in the default (CI) profile: a failing case is reported as found,
        # instead of spending minutes shrinking it
        phases=list(Phase) if thorough else [Phase.explicit, Phase.reuse, Phase.generate],
        database=None,
        print_blob=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
    )


# ---------------------------------------------------------------- the environments (tests/gym/test_env_stability.py)
ENV_FULL_CHECK = dict(default=(), thorough=("star", "ball", "cubes", "bunny", "bat"))
"""scenes whose environment gymnasium's ``check_env`` runs at the full construct stage (small
meshes). One check is five attempts plus the reference run, minutes for bunny, cubes and bat
(docs/reliability.md#6-stability-suite), so those and the star and the ball (16-17 s each; their
full construct stages are still run by three fuzz actions each) are checked at full length in the
thorough profile only (at one construct step in the default: tests/gym/test_gym_env.py::test_check_env)"""

FUZZ_ACTIONS = dict(default=dict(star=3, ball=3, cubes=1, bunny=0, bat=0),
                    thorough=dict(star=8, ball=8, cubes=4, bunny=3, bat=2))
"""random Box actions simulated per scene (full construct stage, small meshes; time per action:
docs/reliability.md#6-stability-suite)"""

STIFF_CONSTRUCT = dict(default=("star", "ball", "cubes", "bunny"), thorough=("star", "ball", "cubes", "bunny", "bat"))
"""scenes whose construct stage the stiff baseline (E = 1e13 Pa) must complete (the bat's takes
minutes: thorough profile only; docs/reliability.md#6-stability-suite)"""


def env_profile(table: dict):
    """The profile's entry of one of the tables above."""
    return table[profile_name()]
