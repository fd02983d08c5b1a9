"""Replay memory and the paper's replay sample selection.

Pure functions: :func:`infoq` (Eq. 1-4), :func:`allocate` (Eq. 5), :func:`sample_diversity`
(Eq. 7-8), :func:`greedy_select` / :func:`greedy_forget` (Algorithm 1), and beyond the paper
:func:`structure_forgetting` (how much each stored sample is forgotten).  Policies
(:class:`SelectionPolicy`, :class:`RandomPolicy`, :class:`GreedyPolicy`, Table 4 rows via
:func:`ablation_policy`) decide what the :class:`ReplayMemory` keeps.
"""

from lifelongpr.memory.allocation import allocate, allocate_capped, largest_remainder
from lifelongpr.memory.buffer import ReplayMemory, ReplayRecord
from lifelongpr.memory.forgetting import keep_most_forgotten, structure_forgetting
from lifelongpr.memory.infoq import infoq, kernel_rank
from lifelongpr.memory.selection import (
    ABLATION_ROWS,
    GreedyPolicy,
    RandomPolicy,
    SelectionPolicy,
    ablation_policy,
    greedy_forget,
    greedy_select,
    make_policy,
    sample_diversity,
)

__all__ = [
    "infoq", "kernel_rank", "allocate", "allocate_capped", "largest_remainder",
    "sample_diversity", "greedy_select", "greedy_forget", "structure_forgetting", "keep_most_forgotten",
    "SelectionPolicy", "RandomPolicy", "GreedyPolicy", "ABLATION_ROWS", "ablation_policy", "make_policy",
    "ReplayMemory", "ReplayRecord",
]
