"""Continual-learning strategies, one per file, as hooks on the shared trainer."""

from .base import Phase, StageContext, Strategy
from .ccl import CCL
from .finetune import FineTune
from .incloud import InCloud
from .joint import Joint
from .lifelongpr import LifelongPR

STRATEGIES = {cls.name: cls for cls in (FineTune, InCloud, CCL, Joint, LifelongPR)}

__all__ = ["STRATEGIES", "Phase", "StageContext", "Strategy", "FineTune", "InCloud", "CCL", "Joint",
           "LifelongPR"]
