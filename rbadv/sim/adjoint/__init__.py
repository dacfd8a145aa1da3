"""The adjoint: the differentiable rollout (``rollout``: one torch autograd node per taped step)
and the per-step backward (``backward``: smooth residual, exact and projected matrices, friction VJP)."""
