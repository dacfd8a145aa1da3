"""The tiny test scene (an 80-tet ball on a plane) and the constants the attack, env, sweep and
evaluation tests share; ``tiny_scene`` in conftest.py writes it into a test's folder."""
from __future__ import annotations


import numpy as np


TINY_SCENE = """
name = "tiny"
description = "test scene: an 80-tet ball bouncing on a plane (soft bounds, tight Newton tolerance)"
[physics]
gravity = [0.0, 0.0, -9.8]
dhat = 1e-3
kappa = "adaptive"
friction = 0.0
[integrator]
h = 0.01
bdf_order = 2
newton_tol = 1e-8
[bounds]
E = [1e6, 1e8]
nu = [0.2, 0.4]
rho = [800.0, 11300.0]
alpha_min = 1e-3
optimise_alpha = {alpha}
[bodies.ball]
mesh = {{ generator = "sphere", radius = 0.05, target_tets = 80 }}
reference = {{ E = 1e7, nu = 0.3, rho = 2500.0 }}
attacked = true
[construct]
duration = 0.05
[[construct.bodies]]
body = "ball"
position = [0.0, 0.0, 0.058]
velocity = [0.5, 0.0, -1.0]
[[construct.obstacles]]
name = "floor"
type = "plane"
normal = [0.0, 0.0, 1.0]
point = [0.0, 0.0, 0.0]
[demo]
duration = 0.1
[[demo.bodies]]
body = "ball"
position = [0.0, 0.0, 0.058]
velocity = [0.5, 0.0, -1.0]
[[demo.obstacles]]
name = "floor"
type = "plane"
normal = [0.0, 0.0, 1.0]
point = [0.0, 0.0, 0.0]
[outcome]
rule = "direction"
body = "ball"
after = 0.0
[objective]
{objective}
"""


OBJECTIVE_TABLES = {False: 'kind = "divergence"', True: 'kind = "target_x"\nbody = "ball"\ntarget = 0.0',
                    "velocity": 'kind = "target_velocity"\nvelocity = [0.5, 0.0, 0.0]',
                    "direction": 'kind = "direction"'}


def write_tiny_scene(folder, *, alpha: bool = True, directed: bool | str = False) -> str:
    """Write the tiny test scene into ``folder``; returns its path. directed: False (divergence),
    True (target_x), "velocity" (target_velocity) or "direction" (direction)."""
    objective = OBJECTIVE_TABLES[directed]
    name = f"tiny-{'a' if alpha else 'na'}-{ {False: 'div', True: 'dir', 'velocity': 'vel', 'direction': 'ang'}[directed]}.toml"
    path = folder / name
    path.write_text(TINY_SCENE.format(alpha="true" if alpha else "false", objective=objective))
    return str(path)


def random_action(env, seed):
    """An interior action (alpha column in [0.5, 1]: no near-void tets)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.9, 0.9, size=env.action_space.shape)
    if env.bounds.optimise_alpha:
        x[:, 3] = rng.uniform(0.5, 1.0, size=len(x))
    return x


FILES = ("best_field.npz", "final_field.npz", "history.json", "objective.png", "material.png", "construct.rrd",
         "construct.mcap", "summary.json", "checkpoint.npz", "config.json")


SPINNING_BOX_SCENE = """
name = "spinning-box"
description = "issue 18: a 2 cm box, tilted and spinning, thrown with friction 0.3 onto a table from 5 cm"
[physics]
friction = 0.3
[integrator]
h = 0.005
[bounds]
E = [2.5e9, 6.5e11]
nu = [0.2, 0.4]
rho = [800.0, 11300.0]
[bodies.box]
mesh = { generator = "box", size = [0.02, 0.02, 0.02], target_tets = 150 }
reference = { E = 6.5e10, nu = 0.3, rho = 2500.0 }
attacked = true
[construct]
duration = 0.15
[[construct.bodies]]
body = "box"
position = [0.0, 0.0, 0.05]
[[construct.obstacles]]
name = "table"
type = "plane"
normal = [0.0, 0.0, 1.0]
point = [0.0, 0.0, 0.0]
[demo]
duration = 0.4
[[demo.bodies]]
body = "box"
position = [0.0, 0.0, 0.05]
rotation_deg = [74.0, 14.0, 36.0]
velocity = [0.3, 0.0, 0.0]
angular_velocity = [-4.8, -7.2, -5.2]
[[demo.obstacles]]
name = "table"
type = "plane"
normal = [0.0, 0.0, 1.0]
point = [0.0, 0.0, 0.0]
[outcome]
rule = "direction"
body = "box"
after = 0.0
[calibration]
restitution = 1.0
reason = "test: the most elastic contact the engines have"
[objective]
kind = "divergence"
"""
