"""Losses: batch-hard triplet (all methods but CCL), InCloud / CCL distillation, CCL's InfoNCE."""

from .contrastive import KeyBank, ProjectionHead, info_nce, make_key_model, momentum_update, sample_negatives
from .distillation import angle_matrix, relaxation_weight, similarity_distillation, structure_distillation
from .triplet import BatchHardTripletLoss, batch_hard_mine, pairwise_distances

__all__ = [
    "BatchHardTripletLoss", "batch_hard_mine", "pairwise_distances",
    "structure_distillation", "similarity_distillation", "relaxation_weight", "angle_matrix",
    "ProjectionHead", "KeyBank", "info_nce", "sample_negatives", "momentum_update", "make_key_model",
]
