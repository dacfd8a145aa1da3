"""The attack's optimiser: Adam ascent (relative epsilon) and its step-size schedule."""
from __future__ import annotations

import math

import numpy as np

from rbadv.attack.config import AttackConfig


def step_size(cfg: AttackConfig, k: int) -> float:
    """Adam's step size at iteration k of ``cfg.iterations``: ``lr``, or with ``lr_final`` the
    cosine lr_final + (lr - lr_final) (1 + cos(pi k / (N - 1))) / 2 (lr at k = 0, lr_final at
    the last iteration k = N - 1)."""
    if cfg.lr_final is None or cfg.iterations <= 1:
        return cfg.lr
    c = 0.5 * (1.0 + math.cos(math.pi * min(k, cfg.iterations - 1) / (cfg.iterations - 1)))
    return cfg.lr_final + (cfg.lr - cfg.lr_final) * c


class Adam:
    """Adam ascent on an array variable (float64); state m, v, t is what a checkpoint keeps."""

    def __init__(self, shape, lr: float, beta1: float, beta2: float):
        self.lr, self.beta1, self.beta2 = lr, beta1, beta2
        self.m = np.zeros(shape)
        self.v = np.zeros(shape)
        self.t = 0
        self.eps_abs: float | None = None
        """absolute epsilon, fixed from the first gradient"""

    def step(self, g: np.ndarray, eps_rel: float) -> np.ndarray:
        """The ascent step for gradient ``g`` (to add to the variable)."""
        if self.eps_abs is None:
            rms = float(np.sqrt(np.mean(g * g)))
            self.eps_abs = eps_rel * rms if rms > 0 else eps_rel
        self.t += 1
        self.m = self.beta1 * self.m + (1 - self.beta1) * g
        self.v = self.beta2 * self.v + (1 - self.beta2) * g * g
        mh = self.m / (1 - self.beta1**self.t)
        vh = self.v / (1 - self.beta2**self.t)
        return self.lr * mh / (np.sqrt(vh) + self.eps_abs)

    def state(self) -> dict:
        return dict(adam_m=self.m, adam_v=self.v, adam_t=np.array(self.t),
                    adam_eps=np.array(np.nan if self.eps_abs is None else self.eps_abs))

    def load(self, z) -> None:
        self.m, self.v, self.t = np.array(z["adam_m"]), np.array(z["adam_v"]), int(z["adam_t"])
        e = float(z["adam_eps"])
        self.eps_abs = None if not math.isfinite(e) else e
