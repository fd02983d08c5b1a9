"""PatchAugNet speed: training and inference clouds/s, peak memory, fp32 and bf16 autocast.

Run:  python benchmarks/bench_patchaugnet.py [--batches 8 32] [--steps 2]

One JSON line per measurement (same helpers and conventions as ``bench_pointnetvlad.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_pointnetvlad import infer_speed, train_speed  # noqa: E402

from lifelongpr.models import create_model  # noqa: E402
from lifelongpr.models.pointops import farthest_point_sample, knn  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = create_model("patchaugnet", seed=0)
    for bsz in args.batches:
        clouds = torch.rand(bsz, args.points, 3) * 2 - 1
        t = time.perf_counter()
        farthest_point_sample(clouds, 1024)
        fps_ms = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        knn(clouds[:, :1024], clouds, 20)
        knn_ms = (time.perf_counter() - t) * 1e3
        print(json.dumps({"bench": "patchaugnet", "kind": "pointops", "batch": bsz,
                          "fps_1024_of_4096_ms": round(fps_ms, 1), "knn20_1024x4096_ms": round(knn_ms, 1)}),
              flush=True)
        for precision in args.precisions:
            tr, tr_mem = train_speed(model, clouds, precision, args.steps)
            inf, inf_mem = infer_speed(model, clouds, precision, args.steps)
            print(json.dumps({"bench": "patchaugnet", "precision": precision, "batch": bsz,
                              "points": args.points, "threads": args.threads,
                              "train_clouds_per_s": round(tr, 2), "infer_clouds_per_s": round(inf, 2),
                              "train_peak_mib": round(tr_mem), "infer_peak_mib": round(inf_mem)}),
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
