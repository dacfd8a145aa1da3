"""The benchmarks' shared harness and reference models (what ``scripts/`` have in common).

``scripts/`` (benchmarks and studies) import what more than one of them uses from here, never
from each other:

- :mod:`rbadv.bench.explicit_peer`: the explicit peer, a reference explicit integrator of the
  drop test (symplectic Euler, lumped mass, penalty plane) behind docs/speed-accuracy.md's and
  docs/peers.md's converged answer;
- :mod:`rbadv.bench.impacts`: the first impact's restitution read off centre-of-mass samples, and
  one construct-stage run (``run_stage``) as the impact benchmarks and the damping calibration take it;
- :mod:`rbadv.bench.drop_timing`: the timed sphere drop of ``scripts/bench_sim.py`` (also run
  in-process by ``scripts/bench_attack.py``);
- :mod:`rbadv.bench.harness`: writing a result's JSON (atomically) with its PNG beside it.

The package sits at the top of the import graph: it may import any of rbadv, and nothing else in
rbadv imports it (``tests/test_package.py``). Its modules import only the standard library and numpy at
module level; the simulator is imported inside the functions that run it.
"""
