"""Gymnasium attacker environments, one id per paper scene, registered on ``import rbadv``.

``rbadv/Ball-v0``, ``rbadv/Star-v0``, ``rbadv/Bunny-v0``, ``rbadv/Cubes-v0``, ``rbadv/Bat-v0``:
``rbadv.gym.env.AttackEnv`` on that scene (string entry points: the simulator is imported only
when an environment is made). Keyword arguments of ``gymnasium.make`` go to ``AttackEnv``
(``size="small"``, ``gradients=True``, ``max_steps=...``, ...). One episode is a sequence of
attempts (one material field per step), truncated after ``MAX_EPISODE_STEPS`` steps.
"""
from __future__ import annotations

ENV_IDS = {
    "ball": "rbadv/Ball-v0",
    "star": "rbadv/Star-v0",
    "bunny": "rbadv/Bunny-v0",
    "cubes": "rbadv/Cubes-v0",
    "bat": "rbadv/Bat-v0",
}
"""scene name -> registered environment id"""

MAX_EPISODE_STEPS = 100
"""attempts per episode before the TimeLimit wrapper truncates it"""

ENTRY_POINT = "rbadv.gym.env:AttackEnv"


def register_envs() -> None:
    """Register every id (idempotent: ids already in gymnasium's registry are left alone)."""
    import gymnasium

    for scene, env_id in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=ENTRY_POINT, kwargs={"scene": scene},
                               max_episode_steps=MAX_EPISODE_STEPS)


register_envs()
