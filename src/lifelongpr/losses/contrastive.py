"""CCL's contrastive machinery (Cui & Chen, RA-L 2023; REFERENCE.md §2).

Following the public code (cloudcjf/CCL ``training/trainer_continual.py``, ``models/minkloc.py``):

* :class:`ProjectionHead`: ``Linear(256, 256, bias=False) - BatchNorm1d - ReLU - Linear(256, 128)``
  on the 256-d descriptor; queries and keys are the L2-normalised projections.
* A momentum key encoder (a copy of backbone + head, :func:`make_key_model`) updated by
  :func:`momentum_update` (m = 0.99) once per step, *before* the keys are computed. Only
  parameters are averaged (as MoCo/CCL do); the key model's BatchNorm keeps its own statistics.
* :class:`KeyBank`: one normalised 128-d key per training sample, indexed by the global sample id
  (``Batch.sample_ids``). CCL initialises it with random unit vectors and then fills it with the
  key encoder's keys of every sample before training; after each step the keys of the batch are
  written back at their own ids.
* :func:`info_nce`: each query (anchor or positive of a pair) has as positive the key of its pair
  partner (``Batch.pair_index``), and as negatives K bank entries drawn uniformly without
  replacement among those outside the query's non-negatives
  (:meth:`lifelongpr.data.loader.TrainingSet.negative_bank_mask`); cross-entropy over
  ``[pos, negs] / 0.07`` averaged over the queries. K = 10000 on the first environment
  (``train_moco``) and 1000 in continual steps (``trainer_continual``: ``self.K = 1000``).

Not pinned down by the public code, decided here: the bank entries for the current batch are the
keys *before* this step's update (CCL writes them back after computing the logits); when a query
has fewer valid bank entries than K, all of them are used (CCL's ``random.sample`` would raise).
"""

from __future__ import annotations

import copy

import torch
import torch.nn as nn
import torch.nn.functional as F


class ProjectionHead(nn.Module):
    """CCL's projector: 256 -> 256 (no bias) -> BN -> ReLU -> 128."""

    def __init__(self, in_dim: int = 256, hidden_dim: int = 256, out_dim: int = 128):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden_dim, bias=False),
            nn.BatchNorm1d(hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, out_dim, bias=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class KeyBank(nn.Module):
    """One unit-norm key per training sample: ``keys`` (num_samples, dim), a buffer (saved in state_dict)."""

    def __init__(self, num_samples: int, dim: int = 128, generator: torch.Generator | None = None):
        super().__init__()
        if num_samples < 1 or dim < 1:
            raise ValueError(f"KeyBank: expected num_samples >= 1 and dim >= 1, got {num_samples}, {dim}")
        keys = torch.randn((num_samples, dim), generator=generator)
        self.register_buffer("keys", F.normalize(keys, dim=1))

    @property
    def num_samples(self) -> int:
        return int(self.keys.shape[0])

    @torch.no_grad()
    def update(self, sample_ids: torch.Tensor, keys: torch.Tensor) -> None:
        """Write the (normalised, detached) ``keys`` at ``sample_ids``."""
        ids = torch.as_tensor(sample_ids, dtype=torch.int64, device=self.keys.device).reshape(-1)
        if keys.shape != (ids.numel(), self.keys.shape[1]):
            raise ValueError(f"KeyBank.update: expected keys of shape ({ids.numel()}, {self.keys.shape[1]}), "
                             f"got {tuple(keys.shape)}")
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self.num_samples):
            raise IndexError(f"KeyBank.update: sample id out of range [0, {self.num_samples})")
        self.keys[ids] = F.normalize(keys.detach().to(self.keys), dim=1)


def sample_negatives(valid_mask: torch.Tensor, num_negatives: int,
                     generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(indices (Q, k), valid (Q, k))``: per row, up to ``num_negatives`` distinct valid columns at random.

    ``k = min(num_negatives, M)``; rows with fewer valid columns mark the surplus ``valid=False``.
    """
    valid_mask = valid_mask.to(torch.bool)
    q, m = valid_mask.shape
    k = max(0, min(int(num_negatives), m))
    scores = torch.rand((q, m), generator=generator)
    scores = scores.masked_fill(~valid_mask.cpu(), -1.0)
    idx = scores.topk(k, dim=1).indices if k else torch.zeros((q, 0), dtype=torch.int64)
    chosen_valid = valid_mask.cpu().gather(1, idx)
    return idx.to(valid_mask.device), chosen_valid.to(valid_mask.device)


def info_nce(queries: torch.Tensor, positive_keys: torch.Tensor, bank_keys: torch.Tensor,
             negative_valid_mask: torch.Tensor, temperature: float = 0.07, num_negatives: int = 10000,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
    """InfoNCE of CCL: ``-log exp(q.k+/T) / (exp(q.k+/T) + sum_neg exp(q.k-/T))`` averaged over queries.

    ``queries`` (Q, D) from the query encoder (gradients flow), ``positive_keys`` (Q, D) from the
    momentum encoder, ``bank_keys`` (M, D), ``negative_valid_mask`` (Q, M) bool (True where a bank
    entry may be a negative). All are L2-normalised here; keys are detached. Returns
    ``(loss, stats)`` with ``positive_score``, ``negative_score`` (mean cosine) and ``num_negatives``
    (mean per query).
    """
    if queries.dim() != 2 or positive_keys.shape != queries.shape:
        raise ValueError(f"queries and positive_keys: expected equal (Q, D), got {tuple(queries.shape)} "
                         f"and {tuple(positive_keys.shape)}")
    if bank_keys.dim() != 2 or bank_keys.shape[1] != queries.shape[1]:
        raise ValueError(f"bank_keys: expected (M, {queries.shape[1]}), got {tuple(bank_keys.shape)}")
    if negative_valid_mask.shape != (queries.shape[0], bank_keys.shape[0]):
        raise ValueError(f"negative_valid_mask: expected {(queries.shape[0], bank_keys.shape[0])}, "
                         f"got {tuple(negative_valid_mask.shape)}")
    q = F.normalize(queries.float(), dim=1)
    k_pos = F.normalize(positive_keys.detach().float(), dim=1)
    bank = F.normalize(bank_keys.detach().float(), dim=1).to(q.device)
    idx, chosen_valid = sample_negatives(negative_valid_mask.to(q.device), num_negatives, generator)
    l_pos = (q * k_pos).sum(dim=1, keepdim=True)
    l_neg = (q @ bank.T).gather(1, idx)
    logits = torch.cat([l_pos, l_neg.masked_fill(~chosen_valid, float("-inf"))], dim=1) / temperature
    target = torch.zeros(q.shape[0], dtype=torch.int64, device=q.device)
    loss = F.cross_entropy(logits, target)
    with torch.no_grad():
        n_valid = chosen_valid.sum()
        stats = {
            "loss": float(loss.detach()),
            "positive_score": float(l_pos.mean()) if q.shape[0] else 0.0,
            "negative_score": float(l_neg[chosen_valid].mean()) if int(n_valid) else 0.0,
            "num_negatives": float(n_valid) / max(1, q.shape[0]),
        }
    return loss, stats


def make_key_model(query_model: nn.Module) -> nn.Module:
    """A frozen deep copy of ``query_model`` to serve as the momentum key encoder."""
    key_model = copy.deepcopy(query_model)
    for p in key_model.parameters():
        p.requires_grad_(False)
    return key_model


@torch.no_grad()
def momentum_update(key_model: nn.Module, query_model: nn.Module, m: float = 0.99) -> None:
    """``theta_k <- m theta_k + (1 - m) theta_q`` over parameters (buffers untouched)."""
    kp, qp = list(key_model.parameters()), list(query_model.parameters())
    if len(kp) != len(qp) or any(a.shape != b.shape for a, b in zip(kp, qp)):
        raise ValueError("momentum_update: key and query models have different parameters")
    for pk, pq in zip(kp, qp):
        pk.mul_(m).add_(pq.detach().to(pk), alpha=1.0 - m)
