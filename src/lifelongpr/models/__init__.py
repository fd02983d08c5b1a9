"""Backbones (PointNetVLAD, MinkLoc3D, PatchAugNet), the registry and the LifelongPR prompt module."""

from .base import Backbone
from .prompt import PromptModule
from .registry import MODEL_NAMES, create_model, model_from_spec, model_spec

__all__ = ["Backbone", "MODEL_NAMES", "PromptModule", "create_model", "model_from_spec", "model_spec"]
