"""NetVLAD pooling and context gating, shared by PointNetVLAD and PatchAugNet.

Layout: local features are channels-last, ``(B, N, C)``. The parameter names
(``cluster_weights``, ``cluster_weights2``, ``hidden1_weights``, ``bn1``, ``bn2``,
``gating_weights``) follow the public PyTorch port (``NetVLADLoupe`` / ``GatingContext``),
so a public state dict loads unchanged.

Maths (per cloud, N local features x_n of width C, K clusters):

- soft assignment ``a_nk = softmax_k(BN(x_n . w_k))`` (BatchNorm over the K assignment logits, as
  in the public code, instead of a cluster bias);
- residual aggregation ``v_ck = sum_n a_nk x_nc - (sum_n a_nk) c_ck`` with learnable centres
  ``c = cluster_weights2``;
- intra-normalisation: each cluster's residual ``v_:k`` is L2-normalised over C.

:class:`NetVLAD` adds the PointNetVLAD head: flatten C-major (index ``c * K + k``, as the
public ``reshape`` of the ``(B, C, K)`` tensor), global L2-normalisation, the FC
``C*K -> output_dim`` (no bias), BatchNorm and optional context gating.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .norm import GlobalBatchNorm1d


class ContextGating(nn.Module):
    """``y = x * sigmoid(BN(x W))`` (the public ``GatingContext`` with ``add_batch_norm=True``)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.gating_weights = nn.Parameter(torch.randn(dim, dim) / math.sqrt(dim))
        self.bn1 = GlobalBatchNorm1d(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gates = torch.sigmoid(self.bn1(x @ self.gating_weights))
        return x * gates


class NetVLADCore(nn.Module):
    """Soft-assignment VLAD with intra-normalisation: ``(B, N, C) -> (B, C, K)``."""

    def __init__(self, feature_size: int, cluster_size: int) -> None:
        super().__init__()
        self.feature_size = feature_size
        self.cluster_size = cluster_size
        scale = 1.0 / math.sqrt(feature_size)
        self.cluster_weights = nn.Parameter(torch.randn(feature_size, cluster_size) * scale)
        self.cluster_weights2 = nn.Parameter(torch.randn(1, feature_size, cluster_size) * scale)
        self.bn1 = GlobalBatchNorm1d(cluster_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        logits = x.reshape(b * n, c) @ self.cluster_weights  # (B*N, K)
        assign = torch.softmax(self.bn1(logits), dim=-1).reshape(b, n, self.cluster_size)
        a_sum = assign.sum(dim=1, keepdim=True)  # (B, 1, K)
        # (B, K, N) @ (B, N, C): the wide operand x stays untransposed (faster GEMM, no copy).
        vlad = torch.bmm(assign.transpose(1, 2).to(x.dtype), x).transpose(1, 2)  # (B, C, K)
        vlad = vlad - a_sum.to(vlad.dtype) * self.cluster_weights2.to(vlad.dtype)
        return F.normalize(vlad, p=2, dim=1)


class NetVLAD(NetVLADCore):
    """PointNetVLAD's NetVLAD head: ``(B, N, C) -> (B, output_dim)`` (the public ``NetVLADLoupe``)."""

    def __init__(self, feature_size: int = 1024, cluster_size: int = 64, output_dim: int = 256,
                 gating: bool = True) -> None:
        super().__init__(feature_size, cluster_size)
        self.hidden1_weights = nn.Parameter(
            torch.randn(feature_size * cluster_size, output_dim) / math.sqrt(feature_size))
        self.bn2 = GlobalBatchNorm1d(output_dim)
        self.context_gating = ContextGating(output_dim) if gating else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        vlad = super().forward(x)  # (B, C, K), C-major flatten as the public code
        vlad = F.normalize(vlad.reshape(vlad.shape[0], -1), p=2, dim=1)
        out = self.bn2(vlad @ self.hidden1_weights)
        if self.context_gating is not None:
            out = self.context_gating(out)
        return out
