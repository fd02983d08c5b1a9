"""Deployment: a map index of descriptors and a recogniser that queries it."""

from .index import PlaceIndex
from .recognizer import PlaceRecognizer

__all__ = ["PlaceIndex", "PlaceRecognizer"]
