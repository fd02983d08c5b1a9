"""The backends by name: ``torch`` (default), ``auto``, and the optional ``spconv`` / ``minkowski``.

The optional backends live in their own modules (:mod:`.spconv_backend`, :mod:`.minkowski_backend`),
imported only when first asked for: importing this package never needs spconv or MinkowskiEngine.
They depend on the shared modules and not on this one, so the registry is the only place that
knows them and no import runs in a circle. Other packages add theirs with :func:`register_backend`.
"""

from __future__ import annotations

import importlib

import torch

from ...errors import LifelongPRError
from .backends import SparseBackend, TorchBackend


class AutoBackend(SparseBackend):
    """``auto``: the backend is picked per convolution from the device of its features.

    On CUDA, spconv when it is installed (its CUDA wheels build the submanifold kernel maps on the
    GPU; ``pip install spconv-cu120`` or the wheel matching the CUDA of your torch), else the torch
    backend; on CPU always the torch backend, which trains MinkLoc3D faster than spconv's CPU
    wheel there (README, Performance). Weights are the same in every backend, so a model trained on
    a GPU with spconv loads and runs on a CPU-only machine.
    """

    name = "auto"

    def conv(self, x, weight, kernel_size, stride=1, dilation=1, transposed=False, out_coords=None):
        backend = backend_for_device(x.feats.device)
        return backend.conv(x, weight, kernel_size, stride, dilation, transposed, out_coords)


def backend_for_device(device: torch.device) -> SparseBackend:
    """What ``auto`` runs on ``device``: spconv on CUDA when installed, else torch."""
    if device.type == "cuda":
        try:
            return get_backend("spconv")
        except (LifelongPRError, ImportError):
            pass
    return get_backend("torch")


_BACKENDS: dict[str, object] = {"torch": TorchBackend, "auto": AutoBackend}
# name -> (module of this package, its backend class), imported on first use
_OPTIONAL = {"spconv": ("spconv_backend", "SpconvBackend"),
             "minkowski": ("minkowski_backend", "MinkowskiBackend")}
_INSTANCES: dict[str, SparseBackend] = {}


def register_backend(name: str, factory) -> None:
    """Register a backend factory (a callable returning a :class:`SparseBackend`)."""
    _BACKENDS[name] = factory
    _INSTANCES.pop(name, None)


def get_backend(name: str = "torch") -> SparseBackend:
    """``"torch"`` (default, no dependency), ``"spconv"`` or ``"minkowski"`` (when installed), or
    ``"auto"`` (see :class:`AutoBackend`)."""
    if isinstance(name, SparseBackend):
        return name
    if name not in _INSTANCES:
        if name not in _BACKENDS and name in _OPTIONAL:
            module, cls = _OPTIONAL[name]
            _BACKENDS[name] = getattr(importlib.import_module(f".{module}", __package__), cls)
        if name not in _BACKENDS:
            raise LifelongPRError(
                f"sparse backend: unknown name {name!r}; expected one of "
                f"{', '.join(repr(n) for n in known_backends())}")
        _INSTANCES[name] = _BACKENDS[name]()
    return _INSTANCES[name]


def known_backends() -> list[str]:
    """Every name :func:`get_backend` accepts, installed here or not."""
    return sorted({*_BACKENDS, *_OPTIONAL})


def available_backends() -> list[str]:
    """Names of the backends that can be created here."""
    names = []
    for name in ("torch", "spconv", "minkowski"):
        try:
            get_backend(name)
        except (LifelongPRError, ImportError):
            continue
        names.append(name)
    return names
