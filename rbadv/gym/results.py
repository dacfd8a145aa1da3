"""Moved to ``rbadv.attack_results`` (the attack problem's results need no Gymnasium); kept for old imports."""
from ..attack_results import Evaluation, failure_record

__all__ = ["Evaluation", "failure_record"]
