"""InfoNCE over the place pairs of one batch (no bank, no key encoder).

Each element of a batch ``[a0, p0, a1, p1, ...]`` is a query; its positive is its pair partner
(``Batch.pair_index``) and its negatives are the elements the batch marks as negatives of it
(``Batch.negatives_mask``: other places, never a non-negative). The logits are cosine
similarities over a temperature; the loss is the cross-entropy of the partner among
``[partner, negatives]``, averaged over the queries that have at least one negative.

Unlike CCL's InfoNCE (:mod:`.contrastive`), which compares projections against a momentum bank,
this term acts on the descriptor itself, so it can sit beside the triplet loss of the same batch
at the same cost (one B x B similarity matrix).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def pair_info_nce(embeddings: torch.Tensor, pair_index: torch.Tensor, negatives_mask: torch.Tensor,
                  temperature: float = 0.1) -> torch.Tensor:
    """Mean InfoNCE of the batch; 0 (with a gradient path) when no query has a negative."""
    if not temperature > 0:
        raise ValueError(f"pair_info_nce: temperature must be > 0, got {temperature}")
    z = F.normalize(embeddings.float(), dim=1)
    sim = z @ z.t() / temperature
    b = z.shape[0]
    rows = torch.arange(b, device=z.device)
    allowed = negatives_mask.clone()
    allowed[rows, pair_index] = True
    allowed[rows, rows] = False
    has_negative = negatives_mask.any(1)
    if not bool(has_negative.any()):
        return sim.sum() * 0.0
    logits = sim.masked_fill(~allowed, float("-inf"))
    log_prob = logits[rows, pair_index] - torch.logsumexp(logits, dim=1)
    return -log_prob[has_negative].mean()
