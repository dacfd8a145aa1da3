"""The simulator's CCD (rbadv.sim.contact.ContactSystem.max_step): ipctk's Tight-Inclusion CCD
with its iteration cap lowered (``CCD_MAX_ITERATIONS``). On a query that reaches the cap the step
stays collision free and within 1 % of the exact time of impact; on an ordinary query (a vertex
0.2 mm above the ground moving 1 mm down) it is what ipctk's default returns (timings:
docs/reliability.md#6-stability-suite)."""
from __future__ import annotations

import numpy as np

from rbadv.sim.contact import ContactGeometry, ContactSystem

RESCALING = 0.8
"""Tight-Inclusion's conservative rescaling of the time of impact (ipctk's default)"""

# A stiff 6-tet box grazing a 4-m triangle ground (tests/sim/test_stability.py::test_impact_on_ground,
# one Newton step of a logged example): vertex 0 crosses z = 0 from 7.4e-8 m to -5.5e-8 m, a query
# that reaches the cap (seconds at ipctk's default: docs/reliability.md#6-stability-suite).
V0 = np.array([[0.39200430835254385, 0.020791161507720993, 7.446582474257557e-08],
               [0.33491411928000236, -0.038401425147391054, 0.06722237848008268],
               [0.38501773232058006, 0.053104945823505376, 0.022516865788756824],
               [0.32792468347073467, -0.006084197239275394, 0.08974184799810896],
               [0.45518546457722686, 0.006085030417990553, 0.04070511160266887],
               [0.39809523192633556, -0.05310373182475116, 0.10793323932875641],
               [0.44819901616671254, 0.03839832927587567, 0.06322434775098042],
               [0.3911059153394459, -0.020790811247299652, 0.1304506594125541]])
V1 = np.array([[0.3977384199511259, 0.02104826494740296, -5.5476223153466675e-08],
               [0.3407402673073451, -0.038395495486418456, 0.06704094717004791],
               [0.3908216175496947, 0.05328174963895751, 0.022653277314228455],
               [0.33378617084106965, -0.0061171021979018, 0.08972911607015077],
               [0.46097744117463935, 0.006127921282457572, 0.04049079130656581],
               [0.40397880023076577, -0.05326590749255237, 0.10760733279813105],
               [0.4540623795977643, 0.03835515521689242, 0.06317574122994672],
               [0.3970262651885791, -0.021043658471531338, 0.13026880247134617]])
FACES = np.array([[4, 6, 7], [0, 6, 4], [4, 7, 5], [0, 4, 5], [2, 7, 6], [0, 2, 6], [2, 3, 7], [0, 3, 2],
                  [1, 5, 7], [0, 5, 1], [1, 7, 3], [0, 1, 3]])
GROUND = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], float)


def _system() -> ContactSystem:
    geom = ContactGeometry([], GROUND, np.array([[0, 1, 2], [0, 2, 3]]), False)
    return ContactSystem(V0, FACES, np.zeros(len(FACES), np.int64), geom, 1e-3)


def test_capped_query_stays_collision_free_and_close_to_the_time_of_impact():
    c = _system()
    A, B = c.collision_vertices(V0), c.collision_vertices(V1)
    step = c.max_step(c.candidates(A, B), A, B)
    toi = V0[0, 2] / (V0[0, 2] - V1[0, 2])  # the only crossing: vertex 0 through z = 0, inside the ground
    assert 0.99 * RESCALING * toi <= step <= RESCALING * toi
    # nothing is crossed on the way to the returned step
    Vs = V0 + step * (V1 - V0)
    assert Vs[:, 2].min() > 0.0


def test_ordinary_query_matches_ipctks_default():
    c = _system()
    lift = np.array([0.0, 0.0, 2e-4])
    A, B = c.collision_vertices(V0 + lift), c.collision_vertices(V1 + lift + np.array([0.0, 0.0, -1e-3]))
    cands = c.candidates(A, B)
    assert not cands.empty()
    default = float(cands.compute_collision_free_stepsize(c.mesh, A, B))
    assert 0.0 < default < 1.0
    assert c.max_step(cands, A, B) == default
