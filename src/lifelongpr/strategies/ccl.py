"""CCL (Cui et al. 2023): continual contrastive learning for place recognition.

- A projection head (Linear 256-256 no bias, BN, ReLU, Linear 256-128) on the descriptor, and a
  momentum key encoder (model + head, m = 0.99).
- A bank holding one 128-d key per training sample (new and replayed), filled by the key encoder
  when a phase starts, and refreshed with every batch's keys.
- InfoNCE (T = 0.07): the query's positive is the key of its paired cloud, its negatives K random
  bank entries outside its non-negatives (K = 10000 in the first stage, 1000 later). No triplet loss.
- Continual stages draw as many replayed samples as new ones per batch and add the
  similarity-distribution distillation KL(softmax(S_old / 0.1) || softmax(S_new / 0.1)) on the
  replayed samples, weighted by lambda * w(epoch), against the frozen previous model.
- Its own optimiser: SGD lr 0.03, momentum 0.9, weight decay 1e-3. Evaluation uses the 256-d
  descriptor (the heads are training-only).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..losses.contrastive import KeyBank, ProjectionHead, info_nce, make_key_model, momentum_update
from ..losses.distillation import relaxation_weight, similarity_distillation
from .base import Phase, StageContext, Strategy


class _QueryEncoder(torch.nn.Module):
    """Model + projection head: the part the momentum key encoder mirrors."""

    def __init__(self, model: torch.nn.Module, head: torch.nn.Module) -> None:
        super().__init__()
        self.model = model
        self.head = head

    def forward(self, clouds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        descriptors = self.model(clouds)
        return descriptors, self.head(descriptors)


class CCL(Strategy):
    name = "ccl"
    plain_first_stage = False  # its first stage already trains with InfoNCE and its own optimiser
    uses_memory = True
    replay_fraction = 0.5

    @dataclass
    class Params:
        name: str = "ccl"
        temperature: float = 0.07
        momentum: float = 0.99
        negatives_first: int = 10000
        negatives_later: int = 1000
        kd_temperature: float = 0.1
        lambda_kd: float = 1.0
        relaxation: bool = True
        lr: float = 0.03
        sgd_momentum: float = 0.9
        weight_decay: float = 1e-3
        projection_dim: int = 128

    def __init__(self, params: dict, train_cfg) -> None:
        super().__init__(params, train_cfg)
        self.head = ProjectionHead(out_dim=self.params.projection_dim)
        self.key_encoder: torch.nn.Module | None = None
        self.bank: KeyBank | None = None
        self._loaded: dict = {}
        self._training_set = None
        self._bank_mask_cache: dict[int, torch.Tensor] = {}

    def phases(self, stage: int) -> list[Phase]:
        cfg, p = self.train_cfg, self.params
        epochs, milestones = self.stage_schedule(stage)
        return [Phase("train", epochs, p.lr, p.weight_decay, milestones, cfg.lr_gamma,
                      optimizer="sgd", momentum=p.sgd_momentum)]

    def uses_batch_expansion(self) -> bool:
        return False  # no triplet loss, so no active-triplet fraction to grow the batch on

    def extra_modules(self) -> dict:
        modules = {"head": self.head}
        if self.key_encoder is not None:
            modules["key_encoder"] = self.key_encoder
        if self.bank is not None:
            modules["bank"] = self.bank
        return modules

    def extra_trainable(self, phase: Phase) -> list[torch.nn.Parameter]:
        return list(self.head.parameters())

    def load_state_dict(self, state: dict) -> None:
        # The key encoder and bank are built when a phase starts; keep their state until then.
        self._loaded = dict(state)
        if "head" in state:
            self.head.load_state_dict(state["head"])

    def before_stage(self, ctx: StageContext) -> None:
        self.head.to(ctx.device)
        self.key_encoder = None
        self.bank = None
        if ctx.stage > 0:
            ctx.teacher = self.make_teacher(ctx.model)

    def before_phase(self, ctx: StageContext, phase: Phase, training_set) -> None:
        self.head.train()
        query = _QueryEncoder(ctx.model, self.head)
        self.key_encoder = make_key_model(query)
        self.key_encoder.train()  # batch statistics, as MoCo's key encoder
        self._training_set = training_set
        self._bank_mask_cache = {}
        self.bank = KeyBank(training_set.num_samples, dim=self.params.projection_dim,
                            generator=torch.Generator().manual_seed(ctx.stage)).to(ctx.device)
        if "key_encoder" in self._loaded and "bank" in self._loaded:
            self.key_encoder.load_state_dict(self._loaded["key_encoder"])
            self.bank.load_state_dict(self._loaded["bank"])
            self._loaded = {}
            return
        self._loaded = {}
        self._fill_bank(ctx, training_set)

    @torch.no_grad()
    def _fill_bank(self, ctx: StageContext, training_set) -> None:
        """Keys of every training sample from the key encoder, before the first batch."""
        batch_size = max(1, self.train_cfg.eval_batch_size)
        for s, dataset in enumerate(training_set.datasets):
            for start in range(0, len(dataset), batch_size):
                idx = list(range(start, min(start + batch_size, len(dataset))))
                clouds = torch.stack([dataset[i] for i in idx]).to(ctx.device)
                _, keys = self.key_encoder(clouds)
                ids = torch.as_tensor([training_set.global_id(s, i) for i in idx], device=ctx.device)
                self.bank.update(ids, keys.float())

    def before_batch(self, ctx: StageContext, phase: Phase, epoch: int) -> None:
        momentum_update(self.key_encoder, _QueryEncoder(ctx.model, self.head), m=self.params.momentum)

    def _negative_mask(self, sample_ids: torch.Tensor) -> torch.Tensor:
        rows = []
        for sid in sample_ids.tolist():
            row = self._bank_mask_cache.get(sid)
            if row is None:
                row = self._training_set.negative_bank_mask([sid])[0]
                self._bank_mask_cache[sid] = row
            rows.append(row)
        return torch.stack(rows)

    def batch_loss(self, ctx: StageContext, phase: Phase, batch, epoch: int):
        p = self.params
        descriptors = ctx.model(batch.clouds, use_prompt=phase.use_prompt)
        queries = self.head(descriptors.float())
        with torch.no_grad():
            _, keys = self.key_encoder(batch.clouds)
            keys = keys.float()
        positive_keys = keys[batch.pair_index]
        k = p.negatives_first if ctx.stage == 0 else p.negatives_later
        generator = torch.Generator().manual_seed(int(torch.randint(0, 2**31 - 1, (1,))))
        mask = self._negative_mask(batch.sample_ids.cpu()).to(queries.device)
        loss, stats = info_nce(queries, positive_keys, self.bank.keys, mask, temperature=p.temperature,
                               num_negatives=k, generator=generator)
        stats = {key: float(v) for key, v in stats.items() if isinstance(v, (int, float, torch.Tensor))
                 and (not isinstance(v, torch.Tensor) or v.numel() == 1)}
        stats["infonce"] = float(loss.detach())
        self._pending_keys = (batch.sample_ids, keys)
        replay = batch.is_replay
        if ctx.teacher is not None and p.lambda_kd > 0 and int(replay.sum()) >= 3:
            with torch.no_grad():
                old = ctx.teacher(batch.clouds[replay], use_prompt=False).float()
            kd = similarity_distillation(descriptors[replay].float(), old, temperature=p.kd_temperature)
            weight = p.lambda_kd * (relaxation_weight(epoch, phase.epochs) if p.relaxation else 1.0)
            loss = loss + weight * kd
            stats["kd"] = float(kd.detach())
            stats["kd_weight"] = float(weight)
        return loss, stats

    def after_batch(self, ctx: StageContext, phase: Phase, batch, epoch: int) -> None:
        ids, keys = self._pending_keys
        self.bank.update(ids.to(keys.device), keys)
