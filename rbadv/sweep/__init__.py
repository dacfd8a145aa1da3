"""Sweeps: a grid of attacks, each point one Ray Tune trial (``rbadv sweep SPEC.toml``).

A spec (TOML) has ``[base]`` (``rbadv attack``'s options, underscores for dashes), ``[axes]``
(lists: the grid, their product), optionally ``[random]`` (``samples`` draws of distributions,
seeded by ``rng_seed``, crossed with the grid) and ``[sweep]`` (``name``, ``cpus_per_trial``,
``max_concurrent``). Every point is validated here, on the driver, by ``rbadv attack``'s own
parser and :class:`rbadv.attack.config.AttackConfig` before anything runs.

A trial (:func:`attack_trial`, in a Ray worker) calls what ``rbadv attack`` calls
(``config_from_args`` + ``run_attack``) with its own thread policy (1 thread per trial CPU),
writing the run folder into its Tune trial directory and reporting every iteration to Tune. The
run folder travels as Tune checkpoints: at each attack checkpoint (so a retried or resumed trial
continues from it) and once complete. Tune persists them under its storage path (the sweep
folder, or ``--storage`` URI on a cluster); the driver copies each finished trial's last
checkpoint to ``OUT/runs/<trial>/`` and rewrites ``sweep.json``/``sweep.csv``; the PNGs come at
the end. Nothing else crosses between nodes. See docs/sweeps.md.

The package: ``spec`` (the spec and its validation), ``trial`` (one trial in a worker),
``driver`` (Ray and Tune, tables, figures).
"""
from rbadv.sweep.driver import SweepResult, collect_trial, init_ray, plot, row, run_calls, run_sweep, write_tables
from rbadv.sweep.spec import (
    DISTRIBUTIONS,
    MANAGED,
    Option,
    Spec,
    SpecError,
    attack_namespace,
    attack_options,
    load_spec,
)
from rbadv.sweep.trial import attack_trial, flipped_fraction, write_atomic

__all__ = [
    "DISTRIBUTIONS", "MANAGED", "Option", "Spec", "SpecError", "SweepResult", "attack_namespace", "attack_options",
    "attack_trial", "collect_trial", "flipped_fraction", "init_ray", "load_spec", "plot", "row",
    "run_calls", "run_sweep", "write_atomic", "write_tables",
]
