"""A backbone with an optional prompt module: H(x) = F(x, P(x)) (the paper's Eq. 10-11)."""

from __future__ import annotations

import torch
from torch import nn

from .base import Backbone


class PromptedModel(nn.Module):
    """The model every strategy trains and every evaluation queries.

    ``prompt`` is None for the plain backbone (every baseline, and LifelongPR's first stage). The
    prompt module only talks to the backbone through its declared prompt input, so the backbone is
    not modified otherwise.
    """

    def __init__(self, backbone: Backbone, prompt: nn.Module | None = None) -> None:
        super().__init__()
        self.backbone = backbone
        self.prompt = prompt

    def forward(self, clouds: torch.Tensor, use_prompt: bool = True) -> torch.Tensor:
        from ..engine.distributed import batch_split

        split = batch_split()  # a training step of a multi-process run: this rank's share
        if split is not None:
            return split(self._describe, clouds, use_prompt)
        return self._describe(clouds, use_prompt)

    def _describe(self, clouds: torch.Tensor, use_prompt: bool) -> torch.Tensor:
        prompt = self.prompt(clouds) if (use_prompt and self.prompt is not None) else None
        return self.backbone(clouds, prompt)

    def add_prompt(self, **prompt_cfg) -> None:
        """Attach a fresh prompt module sized for this backbone (a no-op if one exists)."""
        if self.prompt is None:
            from .prompt import PromptModule

            device = next(self.backbone.parameters()).device
            self.prompt = PromptModule(self.backbone.prompt_dim, **prompt_cfg).to(device)
