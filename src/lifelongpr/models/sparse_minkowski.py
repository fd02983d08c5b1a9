"""MinkowskiEngine backend (optional, only when ``import MinkowskiEngine`` works).

Convolutions only: ``MinkowskiConvolution`` / ``MinkowskiConvolutionTranspose`` functionals with our
(K, in, out) weights. Its global pooling layers are never used (on CPU they return the batch rows
permuted, REFERENCE.md section 5): pooling stays :class:`lifelongpr.models.sparse.GeMPooling`.
MinkowskiEngine orders its output coordinates its own way, so each result is re-indexed onto our
sorted :class:`~lifelongpr.models.sparse.CoordinateSet` by key lookup. Untested here: the engine is
not installed in this environment.
"""

from __future__ import annotations

import torch

from ..errors import LifelongPRError
from .sparse import SparseBackend, SparseTensor, _search, output_set, register_backend

try:  # pragma: no cover - not installed here
    import MinkowskiEngine as ME

    _IMPORT_ERROR: Exception | None = None
except Exception as exc:
    ME = None
    _IMPORT_ERROR = exc


class MinkowskiBackend(SparseBackend):  # pragma: no cover - needs MinkowskiEngine
    name = "minkowski"

    def __init__(self) -> None:
        if ME is None:
            raise LifelongPRError(
                f"sparse backend 'minkowski': MinkowskiEngine is not installed ({_IMPORT_ERROR})")

    def _me_tensor(self, x: SparseTensor):
        cache = x.cset.backend_cache
        manager = cache.get("me_manager")
        if manager is None:
            manager = ME.CoordinateManager(D=3)
            cache["me_manager"] = manager
        return ME.SparseTensor(x.feats, coordinates=x.coords.int(), tensor_stride=x.stride,
                               coordinate_manager=manager)

    def conv(self, x, weight, kernel_size, stride=1, dilation=1, transposed=False, out_coords=None):
        dst = output_set(x.cset, stride, transposed, out_coords)
        st = self._me_tensor(x)
        cls = ME.MinkowskiConvolutionTranspose if transposed else ME.MinkowskiConvolution
        module = cls(weight.shape[1], weight.shape[2], kernel_size=kernel_size, stride=stride,
                     dilation=dilation, bias=False, dimension=3)
        del module.kernel
        module.kernel = weight  # a plain tensor attribute: gradients flow to our parameter
        if transposed:
            target = ME.SparseTensor(torch.zeros(len(dst), 1, dtype=x.feats.dtype), coordinates=dst.coords.int(),
                                     tensor_stride=dst.stride, coordinate_manager=st.coordinate_manager)
            res = module(st, coordinates=target.coordinate_map_key)
        else:
            res = module(st)
        out, out_coords_me = res.F, res.C
        keys = dst.space.encode(out_coords_me.long())
        pos, hit = _search(dst.keys, keys)
        if not bool(hit.all()):
            raise LifelongPRError("minkowski backend: output coordinates differ from the expected set")
        feats = torch.zeros(len(dst), out.shape[1], dtype=out.dtype).index_copy(0, pos, out)
        return SparseTensor(feats, dst)


if ME is not None:  # pragma: no cover
    register_backend("minkowski", MinkowskiBackend)
else:
    def _unavailable():
        raise LifelongPRError(
            f"sparse backend 'minkowski': MinkowskiEngine is not installed ({_IMPORT_ERROR})")

    register_backend("minkowski", _unavailable)
