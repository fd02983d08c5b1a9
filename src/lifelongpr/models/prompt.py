"""LifelongPR's prompt module (paper, "CL framework based on prompt learning"): ``(B, N, 3) -> (B, N, d')``.

``P(x) = MLP_out(Attn(MLP_in(x), Q))``:

- ``MLP_in``: per point, Linear 3 -> 128, ReLU, Linear 128 -> 8 (``dim``);
- ``Q``: 64 learnable prompts of dimension 8 (``num_prompts x dim``), normal(0, 0.02) as BLIP-2's
  query tokens;
- ``num_blocks = 2`` Q-Former-style blocks, each (pre-LayerNorm transformer layout, residual
  around every sub-layer):

  1. self-attention among the prompts: ``Q <- Q + SelfAttn(LN(Q))``;
  2. cross-attention in which the per-point features attend to the prompts:
     ``x <- x + CrossAttn(query=LN(x), key=value=LN(Q))``;
  3. feed-forward on the points: ``x <- x + FFN(LN(x))``, FFN = Linear 8 -> 64, ReLU, Linear 64 -> 8.

  Attention is ``torch.nn.MultiheadAttention`` (``batch_first``, ``num_heads`` heads, no dropout).
- ``MLP_out``: per point, Linear 8 -> 64, ReLU, Linear 64 -> d' (the backbone's ``prompt_dim``).

Choices, documented:

- The paper says the prompts "act as the Query"; its output, however, is one vector per point, so
  the cross-attention takes the points as queries and the prompts as keys/values, as the LifelongPR
  release's ``QFormer`` does (``ca_layers[i](x, query)``). The prompts are then updated only by
  self-attention, so they do not depend on the cloud: they are computed once per forward pass and
  broadcast over the batch.
- The release uses SuperGlue-style attentional propagation (MLP on ``[x, message]``), no LayerNorm,
  4 heads of width 2, one FFN shared by both blocks with dropout 0.5. We use the standard
  transformer block (LayerNorm, one FFN per block, no dropout, 1 head by default) as the brief asks.
- ``MLP_out``'s last layer is initialised to zero (weights and bias), so an untrained prompt module
  outputs exactly zero and ``backbone(x, prompt_module(x)) == backbone(x)``: inserting the module
  after stage 0 starts the continual stage from the trained backbone, unperturbed. Gradients still
  flow: the zero layer gets a non-zero gradient at once (its input is non-zero) and, after the
  first update, the rest of the module does too.
"""

from __future__ import annotations

import torch
from torch import nn

from ..errors import LifelongPRError


class PromptBlock(nn.Module):
    """One Q-Former-style block: prompt self-attention, point-to-prompt cross-attention, point FFN."""

    def __init__(self, dim: int, num_heads: int, ffn_dim: int) -> None:
        super().__init__()
        self.norm_p1 = nn.LayerNorm(dim)
        self.self_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.norm_x1 = nn.LayerNorm(dim)
        self.norm_p2 = nn.LayerNorm(dim)
        self.cross_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.norm_x2 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.ReLU(), nn.Linear(ffn_dim, dim))

    def forward(self, x: torch.Tensor, prompts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        p = self.norm_p1(prompts)
        prompts = prompts + self.self_attn(p, p, p, need_weights=False)[0]
        kv = self.norm_p2(prompts).expand(x.shape[0], -1, -1)
        x = x + self.cross_attn(self.norm_x1(x), kv, kv, need_weights=False)[0]
        x = x + self.ffn(self.norm_x2(x))
        return x, prompts


class PromptModule(nn.Module):
    """Per-point prompts for a backbone's prompt input: ``forward(clouds (B, N, 3)) -> (B, N, prompt_dim)``."""

    def __init__(self, prompt_dim: int, num_prompts: int = 64, dim: int = 8, hidden_in: int = 128,
                 hidden_out: int = 64, num_blocks: int = 2, num_heads: int = 1,
                 ffn_dim: int = 64) -> None:
        super().__init__()
        for key, value in dict(prompt_dim=prompt_dim, num_prompts=num_prompts, dim=dim,
                               hidden_in=hidden_in, hidden_out=hidden_out, num_blocks=num_blocks,
                               num_heads=num_heads, ffn_dim=ffn_dim).items():
            if not isinstance(value, int) or value < (0 if key == "num_blocks" else 1):
                raise LifelongPRError(f"PromptModule: {key} must be a positive integer, got {value!r}")
        if dim % num_heads:
            raise LifelongPRError(f"PromptModule: dim={dim} is not divisible by num_heads={num_heads}")
        self.prompt_dim = prompt_dim
        self.config = dict(prompt_dim=prompt_dim, num_prompts=num_prompts, dim=dim,
                           hidden_in=hidden_in, hidden_out=hidden_out, num_blocks=num_blocks,
                           num_heads=num_heads, ffn_dim=ffn_dim)
        self.mlp_in = nn.Sequential(nn.Linear(3, hidden_in), nn.ReLU(), nn.Linear(hidden_in, dim))
        self.prompts = nn.Parameter(torch.randn(1, num_prompts, dim) * 0.02)
        self.blocks = nn.ModuleList(PromptBlock(dim, num_heads, ffn_dim) for _ in range(num_blocks))
        self.mlp_out = nn.Sequential(nn.Linear(dim, hidden_out), nn.ReLU(),
                                     nn.Linear(hidden_out, prompt_dim))
        nn.init.zeros_(self.mlp_out[-1].weight)
        nn.init.zeros_(self.mlp_out[-1].bias)

    def forward(self, clouds: torch.Tensor) -> torch.Tensor:
        if not isinstance(clouds, torch.Tensor) or clouds.dim() != 3 or clouds.shape[-1] != 3:
            shape = tuple(clouds.shape) if isinstance(clouds, torch.Tensor) else type(clouds).__name__
            raise LifelongPRError(f"PromptModule: expected clouds of shape (B, N, 3), got {shape}")
        x = self.mlp_in(clouds)
        prompts = self.prompts
        for block in self.blocks:
            x, prompts = block(x, prompts)
        return self.mlp_out(x)
