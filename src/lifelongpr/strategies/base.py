"""The contract between a continual-learning strategy and the shared trainer.

A strategy never runs an epoch loop. It says which *phases* a stage has (what trains, with which
optimiser, for how many epochs), which data each batch draws from, and how a batch's loss is made;
the trainer (``lifelongpr.engine.trainer``) does the rest: batches, augmentation, optimisation,
progress, checkpoints and resume.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable

import torch
from torch import nn

from ..config import from_dict
from ..errors import ConfigError


@dataclass
class Phase:
    """One optimisation phase of a stage (two-stage training has two)."""

    name: str
    epochs: int
    lr: float
    weight_decay: float = 0.0
    milestones: list[int] = field(default_factory=list)
    lr_gamma: float = 0.1
    optimizer: str = "adam"  # adam | sgd
    momentum: float = 0.9
    # Which parameters train; everything else is frozen *and* put in eval mode (no BatchNorm drift).
    trainable: str = "all"  # all | backbone | prompt
    use_prompt: bool = False


@dataclass
class StageContext:
    """What a strategy sees of the run while it trains stage ``stage`` on environment ``env``."""

    stage: int
    env: str
    model: nn.Module  # PromptedModel
    device: torch.device
    precision: str
    teacher: nn.Module | None = None  # frozen copy of the previous stage's model, eval mode
    extra: dict[str, Any] = field(default_factory=dict)


class Strategy:
    """Base class: plain training on the current environment with the batch-hard triplet loss.

    Subclasses set ``name``, ``Params`` (a dataclass of their hyperparameters, loaded from
    ``configs/methods/<name>.yaml`` and ``--set method.<key>=...``) and override the hooks.
    """

    name = "base"
    uses_memory = False
    # None: draw batches uniformly over the union of new data and replay; 0.5: half the pairs of
    # each batch are replayed (CCL, LifelongPR).
    replay_fraction: float | None = None
    # Train on every environment seen so far instead of only the current one (Joint).
    trains_on_all_seen = False
    # The first stage is plain triplet training with the shared `train` settings, so its model
    # can be shared between methods (RunConfig.base_model).
    plain_first_stage = True

    @dataclass
    class Params:
        name: str = "base"

    def __init__(self, params: dict, train_cfg) -> None:
        data = dict(params)
        data.setdefault("name", self.name)
        try:
            self.params = from_dict(self.Params, data, prefix="method")
        except ConfigError:
            raise
        self.train_cfg = train_cfg
        from ..losses.triplet import BatchHardTripletLoss

        self.triplet = BatchHardTripletLoss(margin=train_cfg.margin)

    # ---- hooks -----------------------------------------------------------------------------

    def stage_schedule(self, stage: int) -> tuple[int, list[int]]:
        """(epochs, lr milestones) of a plain training stage: the first stage may train longer."""
        cfg = self.train_cfg
        if stage == 0 and cfg.first_stage_epochs > 0:
            milestones = cfg.first_stage_milestones
            return cfg.first_stage_epochs, list(cfg.milestones if milestones is None else milestones)
        return cfg.epochs, list(cfg.milestones)

    def phases(self, stage: int) -> list[Phase]:
        cfg = self.train_cfg
        epochs, milestones = self.stage_schedule(stage)
        return [Phase(name="train", epochs=epochs, lr=cfg.lr, weight_decay=cfg.weight_decay,
                      milestones=milestones, lr_gamma=cfg.lr_gamma)]

    def extra_modules(self) -> dict[str, nn.Module]:
        """Modules the strategy owns besides the model (CCL's heads); saved in checkpoints."""
        return {}

    def extra_trainable(self, phase: Phase) -> list[nn.Parameter]:
        """Parameters of ``extra_modules`` that the phase's optimiser also updates."""
        return []

    def before_stage(self, ctx: StageContext) -> None:
        """Called once when a stage starts (also on resume, before its remaining epochs)."""

    def before_phase(self, ctx: StageContext, phase: Phase, training_set) -> None:
        """Called when a phase starts, with the phase's ``TrainingSet`` (CCL fills its key bank)."""

    def before_batch(self, ctx: StageContext, phase: Phase, epoch: int) -> None:
        """Called before each batch (momentum updates and the like)."""

    def batch_loss(self, ctx: StageContext, phase: Phase, batch, epoch: int
                   ) -> tuple[torch.Tensor, dict[str, float]]:
        """Loss of one batch and the scalar statistics to log (``active_fraction`` drives the
        batch expansion)."""
        embeddings = ctx.model(batch.clouds, use_prompt=phase.use_prompt)
        return self.triplet_term(embeddings, batch)

    def after_batch(self, ctx: StageContext, phase: Phase, batch, epoch: int) -> None:
        """Called after the optimiser step."""

    def uses_batch_expansion(self) -> bool:
        return True

    def state_dict(self) -> dict:
        return {name: module.state_dict() for name, module in self.extra_modules().items()}

    def load_state_dict(self, state: dict) -> None:
        for name, module in self.extra_modules().items():
            if name in state:
                module.load_state_dict(state[name])

    # ---- shared loss terms -------------------------------------------------------------------

    def triplet_term(self, embeddings: torch.Tensor, batch) -> tuple[torch.Tensor, dict]:
        loss, stats = self.triplet(embeddings.float(), batch.positives_mask, batch.negatives_mask)
        stats = {k: float(v) for k, v in stats.items()}
        stats["triplet"] = float(loss.detach())
        return loss, stats

    @staticmethod
    def make_teacher(model: nn.Module) -> nn.Module:
        """A frozen copy of ``model`` in eval mode (REFERENCE.md §4: never a teacher in train mode)."""
        teacher = copy.deepcopy(model)
        teacher.eval()
        for p in teacher.parameters():
            p.requires_grad_(False)
        return teacher


def params_to_dict(params: Any) -> dict:
    return dataclasses.asdict(params)


StrategyFactory = Callable[[dict, Any], Strategy]
