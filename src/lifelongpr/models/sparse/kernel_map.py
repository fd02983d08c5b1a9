"""Kernel maps: which input rows feed which output rows, per kernel offset, for one convolution.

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

Kernel maps (per offset: input rows, output rows) are built with torch ops only (sort and
``searchsorted`` on the coordinate keys) and cached on the output coordinate set per (input set,
kernel, stride, dilation, transposed).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch

from ...errors import LifelongPRError
from .coordinates import _MARGIN, CoordinateSet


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


def pack_kernel_map(per_offset: list, kv: int, identity: int | None, n_in: int, n_out: int,
                    device: torch.device) -> KernelMap:
    """One :class:`KernelMap` from per-offset ``(input rows, output rows)`` (None or empty for an
    offset without pairs; the ``identity`` offset is left implicit)."""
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
    return pack_kernel_map(per, kv, centre, len(cset), len(cset), device)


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
        return pack_kernel_map(per, kv, None, len(src), len(dst), src.keys.device)
    _check_extent(offs, src.stride)
    deltas = src.space.delta(offs * src.stride)
    pos, hit = _search(src.keys, dst.keys[None, :] + deltas[:, None])
    for k in range(kv):
        rows = hit[k].nonzero(as_tuple=True)[0]
        per[k] = (pos[k, rows], rows)
    return pack_kernel_map(per, kv, None, len(src), len(dst), src.keys.device)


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
    return pack_kernel_map(per, kv, None, len(src), len(dst), dst.keys.device)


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
