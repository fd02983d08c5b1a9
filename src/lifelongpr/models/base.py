"""The contract every backbone fulfils (see ``lifelongpr.models.registry.create_model``)."""

from __future__ import annotations

import torch
from torch import nn

from ..errors import LifelongPRError


class Backbone(nn.Module):
    """A place-recognition backbone: a batch of clouds in, one descriptor per cloud out.

    Subclasses set ``name`` (the registry name), ``prompt_dim`` (the width of the per-point prompt
    that the paper's Fig. 4 inserts into this backbone) and ``descriptor_dim``, and keep the keyword
    arguments they were built with in ``self.config`` so a checkpoint can rebuild them.
    """

    name: str = ""
    prompt_dim: int = 0
    descriptor_dim: int = 256

    def __init__(self) -> None:
        super().__init__()
        self.config: dict = {}

    def forward(self, clouds: torch.Tensor, prompt: torch.Tensor | None = None) -> torch.Tensor:
        """``clouds`` (B, N, 3) and an optional ``prompt`` (B, N, prompt_dim) -> (B, descriptor_dim).

        Without a prompt the model is exactly the plain backbone; a zero prompt gives the same output.
        """
        raise NotImplementedError

    @staticmethod
    def check_input(clouds: torch.Tensor, prompt: torch.Tensor | None, prompt_dim: int) -> None:
        """Shape and value checks shared by all backbones; errors say what was expected."""
        if not isinstance(clouds, torch.Tensor) or clouds.dim() != 3 or clouds.shape[-1] != 3:
            shape = tuple(clouds.shape) if isinstance(clouds, torch.Tensor) else type(clouds).__name__
            raise LifelongPRError(f"clouds: expected a tensor of shape (B, N, 3), got {shape}")
        if clouds.shape[0] == 0 or clouds.shape[1] == 0:
            raise LifelongPRError(f"clouds: empty batch or cloud, shape {tuple(clouds.shape)}")
        # A value check needs the data; an exported graph (torch.export, ONNX) cannot branch on it,
        # so it is made only when running eagerly. Shape checks above are static and stay.
        if not torch.compiler.is_compiling() and not torch.isfinite(clouds).all():
            raise LifelongPRError("clouds: contains NaN or infinite coordinates")
        if prompt is not None:
            expected = (clouds.shape[0], clouds.shape[1], prompt_dim)
            if tuple(prompt.shape) != expected:
                raise LifelongPRError(f"prompt: expected shape {expected}, got {tuple(prompt.shape)}")
