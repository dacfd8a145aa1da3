"""The forward step's parts: the incremental potential (``potential``), projected Newton with its
line search (``newton``), Newton's start and motion checks (``initial_guess``), the adaptive
internal steps (``stepping``) and the contact-window rigid step (``rigid_window``)."""
