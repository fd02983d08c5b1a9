"""Continual-learning strategies, one per file, as hooks on the shared trainer."""

from ..plugins import declare_shipped, registered, registered_names
from .base import Phase, StageContext, Strategy
from .ccl import CCL
from .finetune import FineTune
from .incloud import InCloud
from .joint import Joint
from .lifelongpr import LifelongPR
from .lifelongpr_plus import LifelongPRPlus

#: the shipped methods; plugins add theirs through lifelongpr.plugins (see strategy_class)
STRATEGIES = {cls.name: cls for cls in (FineTune, InCloud, CCL, Joint, LifelongPR, LifelongPRPlus)}
declare_shipped("strategy", STRATEGIES)


def strategy_names() -> list[str]:
    """The shipped methods, then those registered by plugins."""
    return sorted(STRATEGIES) + registered_names("strategy")


def strategy_class(name: str) -> type[Strategy] | None:
    """The strategy class of method ``name`` (a plugin's, read on first use), or None."""
    if name in STRATEGIES:
        return STRATEGIES[name]
    return registered("strategy", name)


__all__ = ["STRATEGIES", "Phase", "StageContext", "Strategy", "FineTune", "InCloud", "CCL", "Joint",
           "LifelongPR", "LifelongPRPlus", "strategy_class", "strategy_names"]
