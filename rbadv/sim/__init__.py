"""The differentiable FEM/IPC simulator: the model (never changes) and state (evolves), the
material, energies, contact, the BDF integrator, linear and Krylov solvers, the forward step
(``forward``) and its adjoint (``adjoint``). Imported on use (torch, ipctk)."""
