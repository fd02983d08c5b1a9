"""LifelongPR: diverse InfoQ-allocated replay, a prompt module and two-stage training.

- Stage 0 (the first environment): plain training, no prompt.
- Each later stage (``training_strategy: two-stage``): phase 1 trains the prompt only, the backbone
  frozen in eval mode (Adam 1e-3); phase 2 trains the backbone only, the prompt frozen in eval mode
  (Adam 2e-4). Both minimise the same loss: the triplet loss on the whole batch plus the
  structure-aware distillation (lambda * w(epoch), as InCloud) on the replayed half of each batch,
  against the frozen previous model run without its prompt (as the published runs do).
- ``one-stage`` trains prompt and backbone together; ``prompt-only`` keeps the backbone frozen after
  the first stage (the paper's Table 5). ``prompt: false`` drops the prompt module (Table 4 rows).
- Inference uses the prompt.

The replay selection itself (InfoQ allocation, greedy selection and forgetting) is the replay
memory's policy, configured by the run's ``memory`` section; ``configs/methods/lifelongpr.yaml``
turns it on.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass

import torch

from ..errors import ConfigError
from ..losses.distillation import relaxation_weight, structure_distillation
from .base import Phase, StageContext, Strategy


class LifelongPR(Strategy):
    name = "lifelongpr"
    uses_memory = True
    replay_fraction = 0.5

    @dataclass
    class Params:
        name: str = "lifelongpr"
        lambda_kd: float = 110.0
        relaxation: bool = True
        prompt: bool = True
        training_strategy: typing.Literal["two-stage", "one-stage", "prompt-only"] = "two-stage"
        prompt_epochs: typing.Optional[int] = None  # None: train.epochs
        backbone_epochs: typing.Optional[int] = None  # None: train.epochs
        prompt_lr: float = 1e-3
        backbone_lr: float = 2e-4
        prompt_weight_decay: float = 0.0
        milestones: typing.Optional[list[int]] = None  # None: the midpoint of each phase
        num_prompts: int = 64
        prompt_width: int = 8

    def __init__(self, params: dict, train_cfg) -> None:
        super().__init__(params, train_cfg)
        p = self.params
        for key in ("prompt_epochs", "backbone_epochs"):
            value = getattr(p, key)
            if value is not None and value < 0:
                raise ConfigError(f"method.{key}: expected a non-negative integer, got {value}")
        if not p.prompt and p.training_strategy != "two-stage":
            raise ConfigError("method.training_strategy: one-stage / prompt-only need method.prompt=true")

    def _milestones(self, epochs: int) -> list[int]:
        if self.params.milestones is not None:
            return list(self.params.milestones)
        return [max(1, epochs // 2)] if epochs > 1 else []

    def phases(self, stage: int) -> list[Phase]:
        cfg, p = self.train_cfg, self.params
        if stage == 0:
            return super().phases(stage)
        prompt_epochs = cfg.epochs if p.prompt_epochs is None else p.prompt_epochs
        backbone_epochs = cfg.epochs if p.backbone_epochs is None else p.backbone_epochs
        backbone = Phase("backbone", backbone_epochs, p.backbone_lr, cfg.weight_decay,
                         self._milestones(backbone_epochs), cfg.lr_gamma, trainable="backbone",
                         use_prompt=p.prompt)
        if not p.prompt:
            return [backbone]
        prompt = Phase("prompt", prompt_epochs, p.prompt_lr, p.prompt_weight_decay,
                       self._milestones(prompt_epochs), cfg.lr_gamma, trainable="prompt", use_prompt=True)
        if p.training_strategy == "two-stage":
            return [prompt, backbone]
        if p.training_strategy == "prompt-only":
            return [prompt]
        return [Phase("joint", backbone_epochs, p.backbone_lr, cfg.weight_decay,
                      self._milestones(backbone_epochs), cfg.lr_gamma, trainable="all", use_prompt=True)]

    def before_stage(self, ctx: StageContext) -> None:
        if ctx.stage == 0:
            return
        ctx.teacher = self.make_teacher(ctx.model)
        if self.params.prompt:
            ctx.model.add_prompt(num_prompts=self.params.num_prompts, dim=self.params.prompt_width)

    def batch_loss(self, ctx: StageContext, phase: Phase, batch, epoch: int):
        embeddings = ctx.model(batch.clouds, use_prompt=phase.use_prompt)
        loss, stats = self.triplet_term(embeddings, batch)
        replay = batch.is_replay
        if ctx.teacher is not None and self.params.lambda_kd > 0 and int(replay.sum()) >= 3:
            with torch.no_grad():
                old = ctx.teacher(batch.clouds[replay], use_prompt=False)
            kd = structure_distillation(embeddings[replay].float(), old.float())
            weight = self.params.lambda_kd * (
                relaxation_weight(epoch, phase.epochs) if self.params.relaxation else 1.0)
            loss = loss + weight * kd
            stats["kd"] = float(kd.detach())
            stats["kd_weight"] = float(weight)
        return loss, stats
