"""Gravity: Phi_g = -g^T M q. Its gradient is -(lumped mass) g per vertex; Hessian zero."""
from __future__ import annotations

import torch


def gravity_energy(q: torch.Tensor, lumped: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """-sum_a m_a g . q_a [J]; q (N, 3) [m], lumped (N,) [kg], g (3,) [m/s^2]."""
    return -(lumped[:, None] * q * g[None]).sum()


def gravity_gradient(lumped: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """d Phi_g / d q = -m_a g, shape (N, 3) [N]."""
    return -lumped[:, None] * g[None]
