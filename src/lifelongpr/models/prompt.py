"""LifelongPR's prompt module (paper, "CL framework based on prompt learning"): ``(B, N, 3) -> (B, N, d')``.

``P(x) = MLP_out(Attn(MLP_in(x), Q))``, sample-adaptive as the paper asks: the learnable prompts
``Q`` "act as the Query" and interact with ``MLP_in(x)`` "to extract domain-specific information
related to x", so each cloud gets its own prompts, and each point then reads its cloud's prompts:

- ``MLP_in``: per point, Linear 3 -> 128, ReLU, Linear 128 -> 8 (``dim``): the cloud's features ``f``;
- ``Q``: 64 learnable prompts of dimension 8 (``num_prompts x dim``), normal(0, 0.02) as BLIP-2's
  query tokens, copied for every cloud of the batch;
- ``num_blocks = 2`` Q-Former blocks on the prompts (pre-LayerNorm, residual around every
  sub-layer), each:

  1. self-attention among the prompts: ``Q <- Q + SelfAttn(LN(Q))``;
  2. cross-attention with the prompts as queries and the cloud's features as keys and values:
     ``Q <- Q + CrossAttn(query=LN(Q), key=value=LN(f))`` -- the prompts read the cloud;
  3. feed-forward on the prompts: ``Q <- Q + FFN(LN(Q))``, FFN = Linear 8 -> 64, ReLU, Linear 64 -> 8;

- the read-out: each point attends to its cloud's prompts, ``f <- f + CrossAttn(query=LN(f),
  key=value=LN(Q))``, then ``f <- f + FFN(LN(f))``;
- ``MLP_out``: per point, Linear 8 -> 64, ReLU, Linear 64 -> d' (the backbone's ``prompt_dim``).

Attention is ``torch.nn.MultiheadAttention`` (``batch_first``, ``num_heads`` heads, no dropout). No
positional encoding: the prompts are invariant to the order of the points and each point's output
follows its point (permutation equivariant).

Choices, documented:

- The release's points attend to prompts that never see the cloud (its only cloud-level context is
  an InstanceNorm over the points), which makes each point's prompt a fixed function of its own
  coordinates; REFERENCE.md and the paper's "sample-adaptive" call for the Q-Former pattern above,
  where the cross-attention from the prompts to the cloud is the module's core. The paper does not
  say how the per-point output is read off the prompts: one cross-attention from the points.
- The release uses SuperGlue-style attentional propagation (MLP on ``[x, message]``), no LayerNorm,
  4 heads of width 2 and dropout 0.5; we use the standard transformer block (LayerNorm, one FFN per
  block, no dropout, 1 head by default).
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


class ResidualCrossAttention(nn.Module):
    """``x <- x + CrossAttn(query=LN(x), key=value=LN(context))`` (pre-LayerNorm, residual)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.norm_query = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        kv = self.norm_context(context)
        return x + self.attn(self.norm_query(x), kv, kv, need_weights=False)[0]


class ResidualFFN(nn.Module):
    """``x <- x + FFN(LN(x))``, FFN = Linear dim -> hidden, ReLU, Linear hidden -> dim."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(self.norm(x))


class PromptBlock(nn.Module):
    """One Q-Former block: prompt self-attention, prompts reading the cloud, prompt FFN."""

    def __init__(self, dim: int, num_heads: int, ffn_dim: int) -> None:
        super().__init__()
        self.norm_self = nn.LayerNorm(dim)
        self.self_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.read_cloud = ResidualCrossAttention(dim, num_heads)
        self.ffn = ResidualFFN(dim, ffn_dim)

    def forward(self, prompts: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """``prompts`` (B, k, d) of each cloud, ``features`` (B, N, d) -> the updated prompts."""
        p = self.norm_self(prompts)
        prompts = prompts + self.self_attn(p, p, p, need_weights=False)[0]
        return self.ffn(self.read_cloud(prompts, features))


class PromptReadout(nn.Module):
    """Each point reads its cloud's prompts: point-to-prompt cross-attention, then a point FFN."""

    def __init__(self, dim: int, num_heads: int, ffn_dim: int) -> None:
        super().__init__()
        self.read_prompts = ResidualCrossAttention(dim, num_heads)
        self.ffn = ResidualFFN(dim, ffn_dim)

    def forward(self, features: torch.Tensor, prompts: torch.Tensor) -> torch.Tensor:
        return self.ffn(self.read_prompts(features, prompts))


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
        self.readout = PromptReadout(dim, num_heads, ffn_dim)
        self.mlp_out = nn.Sequential(nn.Linear(dim, hidden_out), nn.ReLU(),
                                     nn.Linear(hidden_out, prompt_dim))
        nn.init.zeros_(self.mlp_out[-1].weight)
        nn.init.zeros_(self.mlp_out[-1].bias)

    def cloud_prompts(self, features: torch.Tensor) -> torch.Tensor:
        """The prompts of each cloud (B, k, d) after the blocks have read its features (B, N, d)."""
        prompts = self.prompts.expand(features.shape[0], -1, -1)
        for block in self.blocks:
            prompts = block(prompts, features)
        return prompts

    def forward(self, clouds: torch.Tensor) -> torch.Tensor:
        if not isinstance(clouds, torch.Tensor) or clouds.dim() != 3 or clouds.shape[-1] != 3:
            shape = tuple(clouds.shape) if isinstance(clouds, torch.Tensor) else type(clouds).__name__
            raise LifelongPRError(f"PromptModule: expected clouds of shape (B, N, 3), got {shape}")
        features = self.mlp_in(clouds)
        return self.mlp_out(self.readout(features, self.cloud_prompts(features)))
