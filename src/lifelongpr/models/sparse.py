"""Sparse 3-D convolution in pure torch, behind a small backend interface.

A :class:`SparseTensor` is a feature matrix ``feats`` (M, C) attached to a :class:`CoordinateSet`:
the integer coordinates ``coords`` (M, 4) = (batch, x, y, z), the tensor ``stride`` and a cache of
kernel maps. Coordinates follow MinkowskiEngine's convention: they are always in units of the finest
grid, so at tensor stride ``s`` every spatial coordinate is a multiple of ``s``.

Every coordinate set keeps its rows sorted by a 64-bit key ``((b * D0 + x') * D1 + y') * D2 + z'``
(primed coordinates shifted into a box shared by all sets derived from the same quantisation). The
key is linear in the coordinates, so the key of ``c + d`` is ``key(c) + key(d)``: a neighbour query
for a kernel offset is one addition and one ``torch.searchsorted`` on the sorted keys (for a
stride-1 convolution one search serves a whole z-column of offsets: see ``_submanifold_map``).

Convolution semantics (the same as MinkowskiEngine with ``generative=False``):

- odd kernel (1, 3, 5), stride 1: output set = input set; offsets ``-(k//2) .. k//2`` times the
  tensor stride (times the dilation); ``out[o] = sum_k in[o + d_k] @ W[k]`` (cross-correlation, as
  ``torch.nn.functional.conv3d``).
- stride ``t`` > 1: output set = ``floor(c / (s t)) * (s t)`` of the input coordinates (the
  downsampled set, cached so two strided convolutions of one set give the same output set).
  Kernel 2 uses the offsets {0, 1}^3 (the 2x2x2 block above the output coordinate), odd kernels the
  centred offsets; ``out[o] = sum_k in[o + d_k s] @ W[k]``.
- transposed: the output is a known finer coordinate set (by default the set the input was
  downsampled from); ``out[f] = sum_k in[f - d_k s_out] @ W[k]``. Kernel 2 stride 2 maps each fine
  voxel to its 2x2x2 block, exactly the reverse of the strided map.

The weight layout is (kernel_volume, in_channels, out_channels), offsets enumerated x-major (z
fastest), so ``W[k] = conv3d_weight[:, :, a, b, c].T`` with ``k = (a * K + b) * K + c``; one
checkpoint loads in every backend.

Kernel maps (per offset: input rows, output rows) are built with torch ops only and cached on the
output coordinate set per (input set, kernel, stride, dilation, transposed). The convolution is a
custom autograd function that runs one offset at a time: gather its input rows, one matmul,
``index_add_`` into its output rows (``index_copy_`` where every output row has exactly one pair;
the centre offset of a stride-1 convolution is a plain dense matmul).
Under ``torch.autocast`` (CPU or CUDA) the gathered rows and the weight are cast to the autocast dtype
(bf16 on CPU) and the products are accumulated in float32.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch import nn

from ..engine.devices import autocast_dtype
from ..errors import LifelongPRError

__all__ = [
    "CoordinateSet",
    "SparseTensor",
    "KernelMap",
    "quantize",
    "kernel_offsets",
    "get_backend",
    "backend_for_device",
    "available_backends",
    "register_backend",
    "SparseBackend",
    "TorchBackend",
    "SparseConv3d",
    "SparseBatchNorm",
    "SparseReLU",
    "GeMPooling",
    "global_avg_pool",
]

# Shift (in finest-grid units) between the smallest coordinate of a quantised batch and the edge of
# the key box: neighbour queries up to this far outside the data stay inside the box.
_MARGIN = 512
_KEY_LIMIT = 2**62


class _Space:
    """The key box shared by all coordinate sets derived from one quantisation."""

    def __init__(self, lo: torch.Tensor, hi: torch.Tensor, batch_size: int) -> None:
        self.origin = lo - _MARGIN  # (3,) int64
        self.backend_cache: dict = {}  # per-quantisation state of a backend (e.g. a coordinate manager)
        dims = (hi - lo + 2 * _MARGIN + 1).tolist()
        self.dims = [int(d) for d in dims]
        self.batch_size = int(batch_size)
        if self.batch_size * math.prod(self.dims) >= _KEY_LIMIT:
            raise LifelongPRError(
                f"sparse coordinates: grid of {self.dims} voxels x batch {batch_size} does not fit a "
                "64-bit key (clouds far too large for the quantisation step?)"
            )
        d1, d2 = self.dims[1], self.dims[2]
        self._mult = torch.tensor([d1 * d2, d2, 1], dtype=torch.int64)
        self._batch_mult = self.dims[0] * d1 * d2
        self._on_device: dict = {}

    def _constants(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """(origin, multipliers) on ``device``, copied there once (not on every encode)."""
        if device not in self._on_device:
            self._on_device[device] = (self.origin.to(device), self._mult.to(device))
        return self._on_device[device]

    def encode(self, coords: torch.Tensor) -> torch.Tensor:
        """(M, 4) int64 -> (M,) int64 keys, ordered like (b, x, y, z) lexicographically."""
        origin, mult = self._constants(coords.device)
        return coords[:, 0] * self._batch_mult + ((coords[:, 1:] - origin) * mult).sum(1)

    def delta(self, offsets: torch.Tensor) -> torch.Tensor:
        """(K, 3) spatial offsets -> (K,) key differences."""
        return (offsets * self._constants(offsets.device)[1]).sum(1)

    def decode(self, keys: torch.Tensor) -> torch.Tensor:
        d0, d1, d2 = self.dims
        z = keys % d2
        rest = keys // d2
        y = rest % d1
        rest = rest // d1
        x = rest % d0
        b = rest // d0
        origin = self._constants(keys.device)[0]
        return torch.stack([b, x + origin[0], y + origin[1], z + origin[2]], 1)


_set_counter = itertools.count()


class CoordinateSet:
    """Sorted unique coordinates (M, 4) = (batch, x, y, z) at one tensor stride, plus caches.

    ``key`` is a process-unique integer naming the set (the cache key); ``parent`` is the set this one
    was downsampled from (None for a quantised set).
    """

    def __init__(self, coords: torch.Tensor, keys: torch.Tensor, stride: int, space: _Space,
                 parent: "CoordinateSet | None" = None) -> None:
        self.coords = coords
        self.keys = keys
        self.stride = int(stride)
        self.space = space
        self.parent = parent
        self.key = next(_set_counter)
        self.children: dict[int, CoordinateSet] = {}
        self.maps: dict[tuple, KernelMap] = {}
        self._counts: torch.Tensor | None = None
        self.backend_cache: dict = {}

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    @property
    def batch_size(self) -> int:
        return self.space.batch_size

    @property
    def batch_index(self) -> torch.Tensor:
        return self.coords[:, 0]

    def batch_counts(self) -> torch.Tensor:
        """(B,) number of voxels of each batch element (rows are grouped by batch, in order)."""
        if self._counts is None:
            self._counts = torch.bincount(self.coords[:, 0], minlength=self.batch_size)
        return self._counts

    def downsample(self, factor: int) -> "CoordinateSet":
        """The set ``floor(c / (stride * factor)) * (stride * factor)`` (cached)."""
        child = self.children.get(factor)
        if child is None:
            new_stride = self.stride * factor
            coarse = self.coords.clone()
            coarse[:, 1:] = torch.div(coarse[:, 1:], new_stride, rounding_mode="floor") * new_stride
            keys, inverse = torch.unique(self.space.encode(coarse), sorted=True, return_inverse=True)
            child = CoordinateSet(self.space.decode(keys), keys, new_stride, self.space, parent=self)
            child.backend_cache["inverse_from_parent"] = inverse
            self.children[factor] = child
        return child


class SparseTensor:
    """Features (M, C) on a :class:`CoordinateSet`."""

    def __init__(self, feats: torch.Tensor, cset: CoordinateSet) -> None:
        if feats.dim() != 2 or feats.shape[0] != len(cset):
            raise LifelongPRError(
                f"sparse tensor: features must be ({len(cset)}, C), got {tuple(feats.shape)}")
        self.feats = feats
        self.cset = cset

    @property
    def coords(self) -> torch.Tensor:
        return self.cset.coords

    @property
    def stride(self) -> int:
        return self.cset.stride

    @property
    def key(self) -> int:
        return self.cset.key

    @property
    def batch_size(self) -> int:
        return self.cset.batch_size

    # MinkowskiEngine-style short names
    F = property(lambda self: self.feats)
    C = property(lambda self: self.coords)

    def replace(self, feats: torch.Tensor) -> "SparseTensor":
        return SparseTensor(feats, self.cset)

    def __add__(self, other: "SparseTensor") -> "SparseTensor":
        if not isinstance(other, SparseTensor):
            return NotImplemented
        if other.cset is not self.cset:
            raise LifelongPRError("sparse tensors: adding features of two different coordinate sets")
        return SparseTensor(self.feats + other.feats, self.cset)

    def __repr__(self) -> str:
        return (f"SparseTensor(M={self.feats.shape[0]}, C={self.feats.shape[1]}, stride={self.stride}, "
                f"batch={self.batch_size})")


def quantize(clouds: torch.Tensor, step: float, point_features: torch.Tensor | None = None,
             return_inverse: bool = False):
    """Voxelise clouds (B, N, 3) with voxel size ``step`` (``floor(xyz / step)``).

    One feature row per occupied voxel: the mean of ``point_features`` (B, N, C) over the points of
    the voxel (differentiable), or the constant 1 when not given. The unique is hash based: each
    (b, x, y, z) becomes one int64 key and ``torch.unique`` runs on the 1-D keys. With
    ``return_inverse`` also returns the voxel row of every point, (B * N,).
    """
    if clouds.dim() != 3 or clouds.shape[-1] != 3:
        raise LifelongPRError(f"quantize: expected clouds of shape (B, N, 3), got {tuple(clouds.shape)}")
    if not step > 0:
        raise LifelongPRError(f"quantize: step must be positive, got {step}")
    b, n, _ = clouds.shape
    if b * n == 0:
        raise LifelongPRError("quantize: empty voxel set (no points)")
    with torch.no_grad():
        pts = clouds.detach().reshape(-1, 3).to(torch.float64)
        if not torch.isfinite(pts).all():
            raise LifelongPRError("quantize: clouds contain NaN or infinite coordinates")
        grid = torch.floor(pts / step).to(torch.int64)
        batch = torch.arange(b, device=clouds.device).repeat_interleave(n)
        space = _Space(grid.min(0).values.cpu(), grid.max(0).values.cpu(), b)
        coords = torch.cat([batch[:, None], grid], 1)
        keys, inverse = torch.unique(space.encode(coords), sorted=True, return_inverse=True)
        cset = CoordinateSet(space.decode(keys), keys, 1, space)
    m = keys.shape[0]
    if point_features is None:
        feats = torch.ones(m, 1, dtype=clouds.dtype, device=clouds.device)
    else:
        pf = point_features.reshape(b * n, -1)
        counts = torch.bincount(inverse, minlength=m).to(pf.dtype)
        feats = torch.zeros(m, pf.shape[1], dtype=pf.dtype, device=pf.device).index_add_(0, inverse, pf)
        feats = feats / counts[:, None]
    out = SparseTensor(feats, cset)
    return (out, inverse) if return_inverse else out


def kernel_offsets(kernel_size: int, dilation: int = 1) -> torch.Tensor:
    """(K^3, 3) int64 offsets, x-major (z fastest): odd kernels centred, kernel 2 -> {0, 1}."""
    if kernel_size == 2:
        r = [0, 1]
    elif kernel_size % 2 == 1 and kernel_size >= 1:
        h = kernel_size // 2
        r = list(range(-h, h + 1))
    else:
        raise LifelongPRError(f"sparse conv: kernel_size must be 1, 2 or odd, got {kernel_size}")
    offs = torch.tensor(list(itertools.product(r, r, r)), dtype=torch.int64)
    return offs * dilation


@dataclass
class KernelMap:
    """Pairs of one convolution: for offset ``k`` the rows ``in_idx[start:end]`` of the input feed
    the rows ``out_idx[start:end]`` of the output (``segments`` = [(k, start, end)], empty offsets
    left out). ``identity`` is the offset whose pairs are all rows to themselves (or None)."""

    in_idx: torch.Tensor
    out_idx: torch.Tensor
    segments: list
    identity: int | None
    n_in: int
    n_out: int

    def pairs(self, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Input and output rows of offset ``k`` (for tests and other backends)."""
        if k == self.identity:
            r = torch.arange(self.n_out, device=self.in_idx.device)
            return r, r
        for kk, s, e in self.segments:
            if kk == k:
                return self.in_idx[s:e], self.out_idx[s:e]
        empty = torch.zeros(0, dtype=torch.int64, device=self.in_idx.device)
        return empty, empty


def _search(sorted_keys: torch.Tensor, queries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions of ``queries`` in ``sorted_keys`` and a hit mask."""
    pos = torch.searchsorted(sorted_keys, queries)
    pos.clamp_(max=max(sorted_keys.shape[0] - 1, 0))
    hit = sorted_keys[pos] == queries
    return pos, hit


def _pack(per_offset: list, kv: int, identity: int | None, n_in: int, n_out: int,
          device: torch.device) -> KernelMap:
    ins, outs, segments, start = [], [], [], 0
    for k in range(kv):
        pair = per_offset[k]
        if pair is None or k == identity:
            continue
        i, o = pair
        if i.numel() == 0:
            continue
        ins.append(i)
        outs.append(o)
        segments.append((k, start, start + i.numel()))
        start += i.numel()
    empty = torch.zeros(0, dtype=torch.int64, device=device)
    return KernelMap(torch.cat(ins) if ins else empty, torch.cat(outs) if outs else empty,
                     segments, identity, n_in, n_out)


def _check_extent(offsets: torch.Tensor, scale: int) -> None:
    if int(offsets.abs().max()) * scale + scale >= _MARGIN:
        raise LifelongPRError(
            f"sparse conv: kernel extent {int(offsets.abs().max()) * scale} exceeds the key margin {_MARGIN}")


def _submanifold_map(cset: CoordinateSet, kernel_size: int, dilation: int) -> KernelMap:
    """Pairs of a stride-1 convolution of a set onto itself.

    The keys of one (b, x, y) column are consecutive integers in z, so the neighbours of a row in
    the column at (dx, dy) all lie in one run of the sorted keys: one ``searchsorted`` per column
    finds the run's start (the lowest z offset), and the next few sorted keys are compared directly.
    That is K^2 / 2 searches instead of K^3 / 2. Offsets k and K^3-1-k are opposite: only the first
    half is searched (the centre column's lower half needs no search: those neighbours are the rows
    just before each row), the other half is the same pairs swapped.
    """
    offs = kernel_offsets(kernel_size, dilation)
    kv = offs.shape[0]
    centre = kv // 2
    device = cset.keys.device
    _check_extent(offs, cset.stride)
    per: list = [None] * kv
    if centre:
        k_side, h = kernel_size, kernel_size // 2
        step = cset.stride * dilation       # key distance between z-neighbouring offsets
        span = 2 * h * step                 # key extent of one column of offsets
        run = 2 * h * dilation + 1          # most rows of one set that fit in that extent
        keys, m = cset.keys, len(cset)
        rows = torch.arange(m, device=device)
        # hits as flat (offset k < centre, output row, input row) triplets
        hit_k, hit_out, hit_in = [], [], []
        n_cols = h * k_side + h             # columns before the centre column
        if n_cols:
            col = torch.arange(n_cols, device=device)
            lowest = torch.stack([(col // k_side - h) * step, (col % k_side - h) * step,
                                  torch.full_like(col, -h * step)], 1)
            start_keys = keys[None, :] + cset.space.delta(lowest)[:, None]       # (n_cols, m)
            first = torch.searchsorted(keys, start_keys)
            # keys are sorted: a column with no key in range at its first position has none at all,
            # so the run is scanned only where the first one hits (a few % of the rows at 0.01 m)
            gap = keys[first.clamp(max=m - 1)] - start_keys
            c, r = ((first < m) & (gap <= span)).nonzero(as_tuple=True)
            first, start_keys = first[c, r], start_keys[c, r]
            for j in range(run):
                pos = first + j
                found = keys[pos.clamp(max=m - 1)] - start_keys
                ok = (pos < m) & (found <= span) & (found % step == 0)
                hit_k.append(c[ok] * k_side + found[ok] // step)
                hit_out.append(r[ok])
                hit_in.append(pos[ok])
        for j in range(1, h * dilation + 1):  # centre column, below: rows r - j of the same column
            below = keys[j:] - keys[:-j]
            ok = (below <= h * step) & (below % step == 0)
            r = rows[j:][ok]
            hit_k.append(n_cols * k_side + h - below[ok] // step)
            hit_out.append(r)
            hit_in.append(r - j)
        kk, out_rows, in_rows = torch.cat(hit_k), torch.cat(hit_out), torch.cat(hit_in)
        order = torch.argsort(kk * m + out_rows)  # by offset, then output row (keys are unique)
        kk, out_rows, in_rows = kk[order], out_rows[order], in_rows[order]
        counts = torch.bincount(kk, minlength=centre).tolist()
        begin = 0
        for k in range(centre):
            e = begin + counts[k]
            o, i = out_rows[begin:e], in_rows[begin:e]
            per[k] = (i, o)
            per[kv - 1 - k] = (o, i)
            begin = e
    return _pack(per, kv, centre, len(cset), len(cset), device)


def _strided_map(src: CoordinateSet, dst: CoordinateSet, kernel_size: int, stride: int,
                 dilation: int) -> KernelMap:
    offs = kernel_offsets(kernel_size, dilation).to(src.keys.device)
    kv = offs.shape[0]
    per: list = [None] * kv
    if kernel_size == stride and dilation == 1 and dst is src.children.get(stride):
        # every input lies in exactly one block: offset index from the position inside the block
        inverse = dst.backend_cache["inverse_from_parent"]
        rel = torch.div(src.coords[:, 1:] - dst.coords[inverse, 1:], src.stride, rounding_mode="floor")
        code = (rel[:, 0] * kernel_size + rel[:, 1]) * kernel_size + rel[:, 2]
        order = torch.argsort(code, stable=True)
        counts = torch.bincount(code, minlength=kv).tolist()
        start = 0
        for k in range(kv):
            e = start + counts[k]
            i = order[start:e]
            per[k] = (i, inverse[i])
            start = e
        return _pack(per, kv, None, len(src), len(dst), src.keys.device)
    _check_extent(offs, src.stride)
    deltas = src.space.delta(offs * src.stride)
    pos, hit = _search(src.keys, dst.keys[None, :] + deltas[:, None])
    for k in range(kv):
        rows = hit[k].nonzero(as_tuple=True)[0]
        per[k] = (pos[k, rows], rows)
    return _pack(per, kv, None, len(src), len(dst), src.keys.device)


def _transposed_map(src: CoordinateSet, dst: CoordinateSet, kernel_size: int, stride: int,
                    dilation: int) -> KernelMap:
    """``src`` the coarse set, ``dst`` the known fine set."""
    offs = kernel_offsets(kernel_size, dilation).to(dst.keys.device)
    kv = offs.shape[0]
    fwd = src.maps.get((dst.key, kernel_size, stride, dilation, False))
    if fwd is not None:  # the reverse of the strided map dst -> src (cached on src, the coarse set)
        return KernelMap(fwd.out_idx, fwd.in_idx, fwd.segments, None, fwd.n_out, fwd.n_in)
    _check_extent(offs, dst.stride)
    deltas = dst.space.delta(offs * dst.stride)
    pos, hit = _search(src.keys, dst.keys[None, :] - deltas[:, None])
    per: list = [None] * kv
    for k in range(kv):
        rows = hit[k].nonzero(as_tuple=True)[0]
        per[k] = (pos[k, rows], rows)
    return _pack(per, kv, None, len(src), len(dst), dst.keys.device)


def output_set(cset: CoordinateSet, stride: int, transposed: bool,
               out_cset: CoordinateSet | None) -> CoordinateSet:
    """The output coordinate set of a convolution (shared by all backends)."""
    if transposed:
        if out_cset is None:
            target = cset
            for _ in range(max(int(round(math.log2(stride))), 0) if stride > 1 else 0):
                target = target.parent if target is not None else None
            if stride > 1 and (target is None or target.stride * stride != cset.stride):
                raise LifelongPRError(
                    "transposed sparse conv: no finer coordinate set known; pass out_coords")
            out_cset = target if stride > 1 else cset
        if out_cset.stride * stride != cset.stride:
            raise LifelongPRError(
                f"transposed sparse conv: output stride {out_cset.stride} x {stride} != input stride "
                f"{cset.stride}")
        return out_cset
    if out_cset is not None:
        return out_cset
    return cset.downsample(stride) if stride > 1 else cset


def build_kernel_map(src: CoordinateSet, dst: CoordinateSet, kernel_size: int, stride: int = 1,
                     dilation: int = 1, transposed: bool = False) -> KernelMap:
    """The cached kernel map of a convolution from ``src`` to ``dst``."""
    cache_key = (src.key, kernel_size, stride, dilation, transposed)
    km = dst.maps.get(cache_key)
    if km is None:
        with torch.no_grad():
            if transposed:
                km = _transposed_map(src, dst, kernel_size, stride, dilation)
            elif stride == 1 and src is dst and kernel_size % 2 == 1:
                km = _submanifold_map(src, kernel_size, dilation)
            else:
                km = _strided_map(src, dst, kernel_size, stride, dilation)
        dst.maps[cache_key] = km
    return km


# ---------------------------------------------------------------------------------------------
# gather - matmul - scatter


def _compute_dtype(x: torch.Tensor) -> torch.dtype:
    return autocast_dtype(x.device) or x.dtype


def _pair_rows(km: KernelMap, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The map's input and output rows on ``device`` (cached per device)."""
    cache = getattr(km, "_device_cache", None)
    if cache is None:
        cache = km._device_cache = {}
    if device not in cache:
        cache[device] = (km.in_idx.to(device), km.out_idx.to(device))
    return cache[device]


# oneDNN, which runs torch's bf16 / fp16 matmuls on CPU, compiles a kernel for every new matrix
# shape: 1-3 ms for each new row count, and every batch of clouds brings new pair counts (a bf16
# MinkLoc3D step at B=8 spent 0.6 s of its 1.0 s compiling). Rounding row counts up to eight sizes per
# power of two makes the shapes recur from batch to batch at the price of at most 1/8 more rows.
def _pads_rows(dtype: torch.dtype, device: torch.device) -> bool:
    return device.type == "cpu" and dtype in (torch.bfloat16, torch.float16)


def _bucket_step(n: int) -> int:
    """Spacing of the sizes in ``n``'s power of two (eight per power; every size up to 16)."""
    return 1 if n <= 16 else 1 << (n.bit_length() - 4)


def _bucket(n: int) -> int:
    """``n`` rounded up to one of eight sizes per power of two."""
    q = _bucket_step(n)
    return -(-n // q) * q


def _bucket_floor(n: int) -> int:
    """The largest of those sizes that is at most ``n``."""
    q = _bucket_step(n)
    return n // q * q


def _padded_pairs(km: KernelMap, device: torch.device) -> list:
    """Per offset ``(k, n, in_rows, out_rows)``: its ``n`` pairs' rows padded to ``_bucket(n)`` with
    row 0 (cached per device). Products of padding rows are dropped (forward, input gradient) or
    multiplied by zeroed gradient rows (weight gradient)."""
    cache = getattr(km, "_padded_cache", None)
    if cache is None:
        cache = km._padded_cache = {}
    if device not in cache:
        in_idx, out_idx = _pair_rows(km, device)
        padded = []
        for k, s, e in km.segments:
            n = e - s
            pad = _bucket(n) - n
            i, o = in_idx[s:e], out_idx[s:e]
            if pad:
                zeros = torch.zeros(pad, dtype=i.dtype, device=device)
                i, o = torch.cat([i, zeros]), torch.cat([o, zeros])
            padded.append((k, n, i, o))
        cache[device] = padded
    return cache[device]


def _offset_rows(km: KernelMap, device: torch.device, pad: bool) -> list:
    """``(k, n, in_rows, out_rows)`` per offset, padded to bucket sizes when ``pad``."""
    if pad:
        return _padded_pairs(km, device)
    in_idx, out_idx = _pair_rows(km, device)
    return [(k, e - s, in_idx[s:e], out_idx[s:e]) for k, s, e in km.segments]


def _padded_tail(x: torch.Tensor, head: int) -> torch.Tensor:
    """The rows of ``x`` after ``head``, with zero rows appended up to a bucket size."""
    tail = x.shape[0] - head
    return torch.cat([x[head:], x.new_zeros(_bucket(tail) - tail, x.shape[1])])


def _dense_mm(a: torch.Tensor, w: torch.Tensor, acc_dtype: torch.dtype, pad: bool) -> torch.Tensor:
    """``a @ w`` in ``acc_dtype``; with ``pad`` as a bucket-sized head and a padded tail (see above)."""
    n = a.shape[0]
    head = _bucket_floor(n) if pad else n
    if head == n:
        return (a @ w).to(acc_dtype)
    out = torch.empty(n, w.shape[1], dtype=acc_dtype, device=a.device)
    out[:head] = a[:head] @ w
    out[head:] = (_padded_tail(a, head) @ w)[: n - head]
    return out


def _dense_tmm(a: torch.Tensor, g: torch.Tensor, acc_dtype: torch.dtype, pad: bool) -> torch.Tensor:
    """``a.t() @ g`` in ``acc_dtype``, the rows (the contracted dimension) split as in _dense_mm."""
    n = a.shape[0]
    head = _bucket_floor(n) if pad else n
    if head == n:
        return (a.t() @ g).to(acc_dtype)
    tail = _padded_tail(a, head).t() @ _padded_tail(g, head)
    return (a[:head].t() @ g[:head]).to(acc_dtype) + tail.to(acc_dtype)


def _covers_each_row_once(km: KernelMap, side: str) -> bool:
    """Whether every ``side`` ("in" or "out") row of the map is in exactly one pair (cached).

    Kernel-2 stride-2 maps are such maps (each fine voxel lies in one block): the fine side's sum
    over offsets then writes each row once (``index_copy_`` into an uninitialised matrix) instead of
    adding into a zeroed one (the transposed convolution's output, the strided one's input gradient).
    """
    cache = getattr(km, "_once_cache", None)
    if cache is None:
        cache = km._once_cache = {}
    if side not in cache:
        rows, n = (km.out_idx, km.n_out) if side == "out" else (km.in_idx, km.n_in)
        cache[side] = bool(km.identity is None and n > 0 and rows.numel() == n
                           and (torch.bincount(rows, minlength=n) == 1).all())
    return cache[side]


def _start_sum(km: KernelMap, side: str, rows: int, cols: int, dtype, device) -> torch.Tensor:
    """The matrix the offsets' products are summed into, when no identity offset starts it."""
    if _covers_each_row_once(km, side):
        return torch.empty(rows, cols, dtype=dtype, device=device)
    return torch.zeros(rows, cols, dtype=dtype, device=device)


def _add_rows(total: torch.Tensor, km: KernelMap, side: str, rows: torch.Tensor, values: torch.Tensor) -> None:
    """``total[rows] += values`` for the rows of one offset (unique within it); a copy where every
    row of the map has exactly one pair."""
    values = values if values.dtype == total.dtype else values.to(total.dtype)
    if _covers_each_row_once(km, side):
        total.index_copy_(0, rows, values)
    else:
        total.index_add_(0, rows, values)


class _GatherMatmulScatter(torch.autograd.Function):
    """out = sum_k scatter(out_k, gather(in_k, x) @ W[k]); weight (K, Cin, Cout).

    One offset at a time: gather its input rows, one matmul, ``index_add_`` into the output rows;
    the identity offset is a dense matmul that starts the sum. Per offset the working set is a few
    MB; batching all offsets into one padded gather and grouped ``bmm`` streamed hundreds of MB
    through memory and ran 3x slower here (81k voxels, 64 -> 64 channels, kernel 3: 0.115 s
    against 0.037 s on 2 threads).
    """

    @staticmethod
    def forward(ctx, feats, weight, km: KernelMap, compute_dtype):
        acc_dtype = feats.dtype if feats.dtype == torch.float64 else torch.float32
        xc = feats.to(compute_dtype)
        wc = weight.to(compute_dtype)
        out_dtype = feats.dtype if compute_dtype == feats.dtype else acc_dtype
        pad = _pads_rows(compute_dtype, feats.device)
        if km.identity is not None:
            out = _dense_mm(xc, wc[km.identity], acc_dtype, pad)
        else:
            out = _start_sum(km, "out", km.n_out, weight.shape[2], acc_dtype, feats.device)
        for k, n, i, o in _offset_rows(km, feats.device, pad):
            _add_rows(out, km, "out", o[:n], (xc.index_select(0, i) @ wc[k])[:n])
        ctx.km = km
        ctx.compute_dtype = compute_dtype
        ctx.save_for_backward(feats, weight)
        return out.to(out_dtype)

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        km: KernelMap = ctx.km
        cd = ctx.compute_dtype
        acc_dtype = feats.dtype if feats.dtype == torch.float64 else torch.float32
        g = grad_out.contiguous().to(cd)
        xc = feats.to(cd)
        wc = weight.to(cd)
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        pad = _pads_rows(cd, feats.device)
        grad_w = torch.zeros(weight.shape, dtype=acc_dtype, device=weight.device) if need_w else None
        grad_x = None
        if need_x:
            if km.identity is not None:
                grad_x = _dense_mm(g, wc[km.identity].t(), acc_dtype, pad)
            else:
                grad_x = _start_sum(km, "in", km.n_in, weight.shape[1], acc_dtype, feats.device)
        if need_w and km.identity is not None:
            grad_w[km.identity] = _dense_tmm(xc, g, acc_dtype, pad)
        for k, n, i, o in _offset_rows(km, feats.device, pad):
            g_rows = g.index_select(0, o)
            if need_w:
                g_rows[n:] = 0  # padding rows stay out of the weight gradient
                grad_w[k] = (xc.index_select(0, i).t() @ g_rows).to(acc_dtype)
            if need_x:
                _add_rows(grad_x, km, "in", i[:n], (g_rows @ wc[k].t())[:n])
        if grad_x is not None:
            grad_x = grad_x.to(feats.dtype)
        if grad_w is not None:
            grad_w = grad_w.to(weight.dtype)
        return grad_x, grad_w, None, None


def gather_matmul_scatter(feats: torch.Tensor, weight: torch.Tensor, km: KernelMap) -> torch.Tensor:
    """Differentiable sparse convolution of ``feats`` (n_in, Cin) with ``weight`` (K, Cin, Cout)."""
    return _GatherMatmulScatter.apply(feats, weight, km, _compute_dtype(feats))


# ---------------------------------------------------------------------------------------------
# backends


class SparseBackend:
    """What a backend provides: ``conv``. Coordinates, batch norm and pooling are shared."""

    name = ""

    def conv(self, x: SparseTensor, weight: torch.Tensor, kernel_size: int, stride: int = 1,
             dilation: int = 1, transposed: bool = False,
             out_coords: CoordinateSet | None = None) -> SparseTensor:
        raise NotImplementedError


class TorchBackend(SparseBackend):
    """Pure torch: kernel maps with sort + searchsorted, gather / matmul / index_add_."""

    name = "torch"

    def conv(self, x, weight, kernel_size, stride=1, dilation=1, transposed=False, out_coords=None):
        dst = output_set(x.cset, stride, transposed, out_coords)
        km = build_kernel_map(x.cset, dst, kernel_size, stride, dilation, transposed)
        return SparseTensor(gather_matmul_scatter(x.feats, weight, km), dst)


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
_INSTANCES: dict[str, SparseBackend] = {}


def register_backend(name: str, factory) -> None:
    """Register a backend factory (a callable returning a :class:`SparseBackend`)."""
    _BACKENDS[name] = factory


def get_backend(name: str = "torch") -> SparseBackend:
    """``"torch"`` (default, no dependency), ``"spconv"`` or ``"minkowski"`` (when installed), or
    ``"auto"`` (see :class:`AutoBackend`)."""
    if isinstance(name, SparseBackend):
        return name
    if name not in _INSTANCES:
        if name == "spconv" and name not in _BACKENDS:
            from . import sparse_spconv  # noqa: F401  (registers itself)
        if name == "minkowski" and name not in _BACKENDS:
            from . import sparse_minkowski  # noqa: F401
        if name not in _BACKENDS:
            raise LifelongPRError(
                f"sparse backend: unknown name {name!r}; expected one of 'auto', 'torch', 'spconv', "
                "'minkowski'")
        _INSTANCES[name] = _BACKENDS[name]()
    return _INSTANCES[name]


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


# ---------------------------------------------------------------------------------------------
# layers


class SparseConv3d(nn.Module):
    """Sparse convolution; ``weight`` (kernel_size^3, in, out). ``transposed`` maps back to a known
    finer set (``out_coords`` or the set the input was downsampled from)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 dilation: int = 1, bias: bool = False, transposed: bool = False,
                 backend: str | SparseBackend = "torch") -> None:
        super().__init__()
        kernel_offsets(kernel_size)  # validates
        if stride < 1 or dilation < 1:
            raise LifelongPRError(f"sparse conv: stride and dilation must be >= 1, got {stride}, {dilation}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride, self.dilation = kernel_size, stride, dilation
        self.transposed = transposed
        self.backend = get_backend(backend)
        kv = kernel_size ** 3
        self.weight = nn.Parameter(torch.empty(kv, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        n = (out_channels if transposed else in_channels) * kv
        bound = 1.0 / math.sqrt(n)
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: SparseTensor, out_coords: CoordinateSet | None = None) -> SparseTensor:
        if x.feats.shape[1] != self.in_channels:
            raise LifelongPRError(
                f"sparse conv: expected {self.in_channels} input channels, got {x.feats.shape[1]}")
        y = self.backend.conv(x, self.weight, self.kernel_size, self.stride, self.dilation,
                              self.transposed, out_coords)
        if self.bias is not None:
            y = y.replace(y.feats + self.bias)
        return y

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, transposed={self.transposed}, backend={self.backend.name}")


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over the feature rows."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class SparseReLU(nn.Module):
    def __init__(self, inplace: bool = False) -> None:
        super().__init__()
        self.inplace = inplace

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(torch.relu_(x.feats) if self.inplace else torch.relu(x.feats))


def global_avg_pool(x: SparseTensor) -> torch.Tensor:
    """(B, C) mean of the rows of each batch element, in batch order (index_add_ on the batch id)."""
    b = x.batch_size
    counts = x.cset.batch_counts()
    if bool((counts == 0).any()):
        raise LifelongPRError("global pooling: a batch element has no voxels")
    feats = x.feats
    total = torch.zeros(b, feats.shape[1], dtype=feats.dtype, device=feats.device)
    total = total.index_add(0, x.cset.batch_index, feats)
    return total / counts.to(feats.dtype)[:, None]


class GeMPooling(nn.Module):
    """Generalised mean pooling per batch element with a learnable exponent p (init 3)."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6) -> None:
        super().__init__()
        self.p = nn.Parameter(torch.ones(1) * p)
        self.eps = eps

    def forward(self, x: SparseTensor) -> torch.Tensor:
        feats = x.feats.float() if x.feats.dtype in (torch.float16, torch.bfloat16) else x.feats
        powered = x.replace(_ClampedPower.apply(feats, self.p.to(feats.dtype), self.eps))
        return global_avg_pool(powered).pow(1.0 / self.p)


class _ClampedPower(torch.autograd.Function):
    """``clamp(x, eps) ** p`` with a learnable scalar ``p``, as ``exp(p * log(x))``.

    Autograd's ``pow`` with a tensor exponent takes a second ``pow`` for the input gradient and a
    ``log`` for the exponent's; here the forward's log and power are kept and reused, which halves
    the transcendental work on the largest feature map of MinkLoc3D (M x 256).
    """

    @staticmethod
    def forward(ctx, x, p, eps: float):
        clamped = x.clamp(min=eps)
        log_x = clamped.log()
        y = (log_x * p).exp_()
        ctx.save_for_backward(clamped, p, log_x, y)
        ctx.eps = eps
        return y

    @staticmethod
    def backward(ctx, grad):
        clamped, p, log_x, y = ctx.saved_tensors
        gy = grad * y
        grad_p = None
        if ctx.needs_input_grad[1]:
            grad_p = torch.dot(gy.reshape(-1), log_x.reshape(-1)).reshape(p.shape)
        grad_x = None
        if ctx.needs_input_grad[0]:
            # d/dx x^p = p x^(p-1) = p y / x above eps; the clamp passes no gradient at or below it
            grad_x = gy.mul_(p).div_(clamped).masked_fill_(clamped <= ctx.eps, 0.0)
        return grad_x, grad_p, None
