"""What every stage runs on: errors, checks of frozen inputs, the thread policy, run folders and
plain-JSON conversion."""
from rbadv.runtime.errors import SimulationError

__all__ = ["SimulationError"]
