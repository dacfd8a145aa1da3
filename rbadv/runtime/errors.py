"""Exceptions shared by the whole toolkit."""
from __future__ import annotations


class SimulationError(RuntimeError):
    """A simulation step failed (Newton did not converge, NaN, lost contact guarantee).

    Nothing computed is lost: ``trajectory`` holds every accepted step so far and
    ``diagnostics`` the failing step's record (iterations, residuals, distances).
    """

    def __init__(self, message: str, *, trajectory=None, diagnostics: dict | None = None):
        super().__init__(message)
        self.trajectory = trajectory
        self.diagnostics = diagnostics or {}


def check_finite(name: str, value) -> None:
    """Raise ValueError if an array or tensor holds NaN or Inf (names the field)."""
    import numpy as np

    try:
        import torch

        if isinstance(value, torch.Tensor):
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{name}: contains NaN or Inf (allowed: finite values)")
            return
    except ImportError:  # pragma: no cover
        pass
    arr = np.asarray(value, dtype=float)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or Inf (allowed: finite values)")
