"""lifelongpr-plus: LifelongPR with more replay in the same bytes and an in-batch InfoNCE term.

Everything of the faithful method (:mod:`.lifelongpr`: replay selection, prompt, two-stage
training, distillation) is kept; the variant changes only what its settings name, each of which
can be switched back to the faithful behaviour, so its parts can be measured one at a time:

- ``replay_storage``: how the memory keeps its clouds (:mod:`lifelongpr.data.cloud_storage`).
  The memory's size in bytes stays the faithful one's, ``memory.k_total`` place pairs of float32
  clouds (or ``memory_budget_bytes`` when set), and holds as many pairs as fit in the storage
  format: 2x in float16, 3.99x in int8 (each cloud's centre and scale counted). Replay trains on
  the clouds as the memory gives them back. Training compute does not grow: an epoch is one pass
  over the new environment, and a fixed half of each batch is replayed, whatever the memory holds.
- ``infonce_weight``: an InfoNCE term over the batch's place pairs
  (:func:`lifelongpr.losses.pair_contrastive.pair_info_nce`) beside the triplet loss, the paper's
  own suggestion ("employing contrastive learning, similar to CCL") at the cost of one similarity
  matrix per batch. From the second stage on: the first stage stays the plain base model that
  every method starts from.
- ``teacher_prompt`` (the faithful method's setting): the teacher runs with its prompt.

Nothing here uses test data or environment labels at inference.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass

import torch

from ..data.cloud_storage import check_storage, memory_bytes, pairs_in_budget
from ..data.clouds import POINTS_PER_SUBMAP
from ..errors import ConfigError
from ..losses.pair_contrastive import pair_info_nce
from .base import Phase, StageContext
from .lifelongpr import LifelongPR


class LifelongPRPlus(LifelongPR):
    name = "lifelongpr-plus"

    @dataclass
    class Params(LifelongPR.Params):
        name: str = "lifelongpr-plus"
        replay_storage: typing.Literal["float32", "float16", "int8"] = "int8"
        memory_budget_bytes: int = 0  # 0: memory.k_total pairs of float32 clouds, the faithful size
        infonce_weight: float = 0.0
        infonce_temperature: float = 0.1

    def __init__(self, params: dict, train_cfg) -> None:
        super().__init__(params, train_cfg)
        p = self.params
        check_storage(p.replay_storage, "method.replay_storage")
        if isinstance(p.memory_budget_bytes, bool) or p.memory_budget_bytes < 0:
            raise ConfigError(f"method.memory_budget_bytes: expected bytes >= 0 (0: memory.k_total "
                              f"float32 pairs), got {p.memory_budget_bytes!r}")
        if not p.infonce_weight >= 0:
            raise ConfigError(f"method.infonce_weight: expected a weight >= 0, got {p.infonce_weight!r}")
        if not p.infonce_temperature > 0:
            raise ConfigError(f"method.infonce_temperature: expected a temperature > 0, got "
                              f"{p.infonce_temperature!r}")

    def memory_layout(self, k_total: int) -> tuple[int, str]:
        p = self.params
        budget = p.memory_budget_bytes or memory_bytes(k_total, "float32", POINTS_PER_SUBMAP)
        pairs = pairs_in_budget(budget, p.replay_storage, POINTS_PER_SUBMAP)
        if budget > 0 and pairs < 1:
            one_pair = memory_bytes(1, p.replay_storage, POINTS_PER_SUBMAP)
            raise ConfigError(f"method.memory_budget_bytes: {budget} bytes hold no place pair of "
                              f"{POINTS_PER_SUBMAP}-point clouds in {p.replay_storage} (one pair: "
                              f"{one_pair} bytes)")
        return pairs, p.replay_storage

    def loss_of(self, ctx: StageContext, phase: Phase, batch, epoch: int, embeddings: torch.Tensor):
        loss, stats = super().loss_of(ctx, phase, batch, epoch, embeddings)
        # from the second stage on: the first stage stays the plain one every method shares
        if self.params.infonce_weight > 0 and ctx.stage > 0:
            nce = pair_info_nce(embeddings, batch.pair_index, batch.negatives_mask,
                                self.params.infonce_temperature)
            loss = loss + self.params.infonce_weight * nce
            stats["infonce"] = float(nce.detach())
        return loss, stats


