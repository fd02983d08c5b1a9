"""MinkLoc3D training / inference speed and peak memory, per sparse backend and precision.

    python benchmarks/bench_minkloc3d.py [--batch 8 32] [--backends torch spconv]
        [--precision fp32 bf16] [--steps 3] [--threads 2] [--uniform] [--no-reference]

One JSON line per measurement. Backends: ours on every installed sparse backend, and, when
MinkowskiEngine is installed, ``me-reference``: the network written natively on the engine the way
the public MinkLoc3D code writes it (``minkloc3d_minkowski.py``, fp32 only; its CPU kernels have no
bf16), with our weights copied in. Its descriptors equal ours up to the engine's permuted pooling
rows (``max_abs_diff_vs_torch`` after matching rows). Clouds: 4096 points sampled on the surfaces of a ground plane and
random boxes in [-1, 1] (like normalised LiDAR submaps), or uniform in the cube with --uniform. All
configurations run in this one process, interleaved, on the same batches. Training step = forward,
a batch-hard triplet loss (pairs (0,1), (2,3), ... are positives), backward, Adam step.

bf16 on CPU: oneDNN compiles a matmul kernel for every new shape, and configurations that share the
batches share the shapes, so a later bf16 configuration reuses kernels that the first one paid for.
For a bf16 figure of one backend run it alone (``--backends torch --precision bf16 --steps 10``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

import numpy as np
import torch

from lifelongpr.models.minkloc3d import MinkLoc3D
from lifelongpr.models.sparse import available_backends

REFERENCE = "me-reference"


def box_clouds(batch: int, points: int, rng: np.random.Generator) -> torch.Tensor:
    """Points on a ground plane (z=-1... scaled) and on the faces of 4-10 random boxes."""
    out = np.empty((batch, points, 3), dtype=np.float32)
    for b in range(batch):
        n_boxes = int(rng.integers(4, 11))
        lo = rng.uniform(-1.0, 0.7, (n_boxes, 3))
        lo[:, 2] = -1.0
        size = rng.uniform(0.1, 0.6, (n_boxes, 3))
        # faces: ground (weight 3) + 5 faces per box, area weighted
        areas = [12.0]
        faces = [("ground", None)]
        for i in range(n_boxes):
            sx, sy, sz = size[i]
            for axis, area in ((0, sy * sz), (0, sy * sz), (1, sx * sz), (1, sx * sz), (2, sx * sy)):
                faces.append((axis, i))
                areas.append(area)
        p = np.asarray(areas) / np.sum(areas)
        choice = rng.choice(len(faces), size=points, p=p)
        pts = rng.uniform(0.0, 1.0, (points, 3))
        res = np.empty((points, 3))
        for f, (axis, i) in enumerate(faces):
            sel = choice == f
            if not sel.any():
                continue
            u = pts[sel]
            if axis == "ground":
                res[sel] = np.stack([u[:, 0] * 2 - 1, u[:, 1] * 2 - 1, np.full(len(u), -1.0)], 1)
                continue
            q = lo[i] + u * size[i]
            if axis == 2:
                q[:, 2] = lo[i, 2] + size[i, 2]
            else:
                side = (f - 1) % 5 % 2  # two faces per vertical axis
                q[:, axis] = lo[i, axis] + side * size[i, axis]
            res[sel] = q
        res += rng.normal(0.0, 0.002, res.shape)
        out[b] = np.clip(res, -1, 1)
    return torch.from_numpy(out)


def triplet_loss(d: torch.Tensor, margin: float = 0.2) -> torch.Tensor:
    dist = torch.cdist(d, d)
    b = d.shape[0]
    idx = torch.arange(b)
    pos = idx ^ 1
    pos_d = dist[idx, pos]
    mask = torch.ones(b, b, dtype=torch.bool)
    mask[idx, idx] = False
    mask[idx, pos] = False
    neg_d = dist.masked_fill(~mask, float("inf")).min(1).values
    return torch.relu(pos_d - neg_d + margin).mean()


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--backends", nargs="+", default=None)
    ap.add_argument("--precision", nargs="+", default=["fp32", "bf16"])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--uniform", action="store_true")
    ap.add_argument("--no-reference", action="store_true", help="leave out the native MinkowskiEngine model")
    args = ap.parse_args()
    # MinkowskiEngine multiplies with OpenBLAS and builds kernel maps with OpenMP, whose thread
    # pools torch.set_num_threads does not reach: pin every pool before anything starts one
    pools = {k: str(args.threads) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    if any(os.environ.get(k) != v for k, v in pools.items()):
        os.execve(sys.executable, [sys.executable] + sys.argv, {**os.environ, **pools})
    torch.set_num_threads(args.threads)
    backends = args.backends or available_backends()
    if not args.no_reference and REFERENCE not in backends and "minkowski" in available_backends():
        backends = backends + [REFERENCE]
    rng = np.random.default_rng(0)
    for batch in args.batch:
        if args.uniform:
            clouds = [torch.rand(batch, args.points, 3, generator=torch.Generator().manual_seed(i)) * 2 - 1
                      for i in range(args.steps + 1)]
        else:
            clouds = [box_clouds(batch, args.points, rng) for _ in range(args.steps + 1)]
        configs = [(be, pr) for be in backends for pr in args.precision
                   if not (be == REFERENCE and pr != "fp32")]
        models, opts = {}, {}
        for be, pr in configs:
            torch.manual_seed(0)
            if be == REFERENCE:
                from minkloc3d_minkowski import EngineMinkLoc3D

                ours = MinkLoc3D()  # first, so that it draws the same seeded weights as the others
                models[be, pr] = EngineMinkLoc3D()
                models[be, pr].load_from_ours(ours)
            else:
                models[be, pr] = MinkLoc3D(backend=be)
            opts[be, pr] = torch.optim.Adam(models[be, pr].parameters(), lr=1e-3)
        agreement = {}
        with torch.no_grad():  # same weights, same batch: how close are the descriptors?
            torch.manual_seed(0)
            fresh = MinkLoc3D().eval()
            ref = fresh(clouds[0])
            for c in configs:
                if c[1] != "fp32":
                    continue
                other = models[c].eval()
                d = other(clouds[0])
                match = torch.cdist(ref, d).argmin(1)  # the engine's pooling permutes rows
                agreement[c] = float((ref - d[match]).abs().max())
        times = {c: [] for c in configs}
        infer = {c: [] for c in configs}
        # interleave: step i of every config before step i+1 (warm-up = step 0)
        for i in range(args.steps + 1):
            for c in configs:
                model, opt = models[c], opts[c]
                model.train()
                t0 = time.perf_counter()
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=c[1] == "bf16"):
                    d = model(clouds[i])
                loss = triplet_loss(d.float())
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                if i:
                    times[c].append(time.perf_counter() - t0)
                model.eval()
                t0 = time.perf_counter()
                with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=c[1] == "bf16"):
                    model(clouds[i])
                if i:
                    infer[c].append(time.perf_counter() - t0)
        voxels = int(MinkLoc3D().voxelize(clouds[0]).feats.shape[0])
        for c in configs:
            med = float(np.median(times[c]))
            imed = float(np.median(infer[c]))
            print(json.dumps({"bench": "minkloc3d", "backend": c[0], "precision": c[1], "batch": batch,
                              "points": args.points, "threads": args.threads,
                              "clouds": "uniform" if args.uniform else "boxes",
                              "voxels_level0": voxels,
                              "train_clouds_per_s": round(batch / med, 2),
                              "infer_clouds_per_s": round(batch / imed, 2),
                              "train_step_s": round(med, 3), "steps": args.steps,
                              "max_abs_diff_vs_torch": agreement.get(c),
                              "peak_rss_mb": round(peak_rss_mb(), 1)}), flush=True)


if __name__ == "__main__":
    main()
