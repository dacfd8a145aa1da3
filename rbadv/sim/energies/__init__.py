"""Energies of the incremental potential, one per file: value, gradient, Hessian.

All are torch float64 functions vectorised over tets or vertices; gradients are written
explicitly (not by autograd) so the forward solve is fast, and remain differentiable
with respect to the material parameters, which the adjoint uses.
"""
