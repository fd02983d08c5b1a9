"""FT: plain fine-tuning on each new environment, no memory (the lower bound)."""

from __future__ import annotations

from dataclasses import dataclass

from .base import Strategy


class FineTune(Strategy):
    name = "ft"

    @dataclass
    class Params:
        name: str = "ft"
