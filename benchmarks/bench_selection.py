"""Speed and accuracy of the replay selection functions at Oxford scale.

    python benchmarks/bench_selection.py                 # infoq + greedy at n = 21,711, d = 256
    python benchmarks/bench_selection.py --validate 4000 # also compare against eigvalsh at n = 4000
    python benchmarks/bench_selection.py --exact         # also eigvalsh at full n (~10+ min, 3.8 GB)

One JSON line per measurement on stdout.  Features are synthetic "descriptor-like" vectors: smooth
functions of a random-walk trajectory (consecutive submaps are similar) plus noise, L2-normalised;
``--kind`` picks other families (iso, cluster, lowrank).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
import tracemalloc

import numpy as np

from lifelongpr.memory import greedy_select, sample_diversity
from lifelongpr.memory.infoq import kernel_matrix, kernel_rank


def make_features(kind: str, n: int, d: int = 256, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(positions (n, 2) metres, L2-normalised features (n, d))."""
    rng = np.random.default_rng(seed)
    steps = rng.standard_normal((n, 2)) * 8.0
    pos = np.cumsum(steps, axis=0)
    if kind == "traj":
        w = rng.standard_normal((2, d)) / 300.0
        ph = rng.uniform(0, 2 * np.pi, d)
        f = np.cos(pos @ w + ph) + 0.2 * rng.standard_normal((n, d))
    elif kind == "iso":
        f = rng.standard_normal((n, d))
    elif kind == "cluster":
        c = rng.standard_normal((40, d))
        f = c[rng.integers(0, 40, n)] + 0.5 * rng.standard_normal((n, d))
    elif kind == "lowrank":
        f = rng.standard_normal((n, 12)) @ rng.standard_normal((12, d)) + 0.3 * rng.standard_normal((n, d))
    else:
        raise SystemExit(f"unknown --kind {kind}")
    return pos, f / np.linalg.norm(f, axis=1, keepdims=True)


def emit(**kw) -> None:
    print(json.dumps(kw), flush=True)


def load_average() -> float:
    try:
        with open("/proc/loadavg") as fh:
            return float(fh.read().split()[0])
    except OSError:
        return float("nan")


def sgemm_gflops(m: int = 2048, reps: int = 3) -> float:
    """The machine's float32 GEMM rate right now (the inertia path is ~95% GEMM at large n)."""
    a = np.random.default_rng(0).random((m, m), dtype=np.float32)
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - t0)
    return 2 * m**3 / best / 1e9


def measure_rank(f: np.ndarray, **kw) -> dict:
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tracemalloc.start()
    t0, c0 = time.perf_counter(), time.process_time()
    rank, s1 = kernel_rank(f, **kw)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"rank": rank, "infoq": rank / f.shape[0], "sigma1": s1, "seconds": round(dt, 2),
            "cpu_seconds": round(cpu, 2), "tracemalloc_peak_gb": round(peak / 2**30, 3), "maxrss_gb": round(rss1 / 2**20, 3),
            "maxrss_growth_gb": round((rss1 - rss0) / 2**20, 3)}


def exact_rank(f: np.ndarray, gamma: float = 0.2, eps: float = 1e-6) -> tuple[int, float, float]:
    t0 = time.perf_counter()
    if f.shape[0] <= 8000:
        sv = np.abs(np.linalg.eigvalsh(kernel_matrix(f, gamma)))
    else:
        # numpy's bundled OpenBLAS segfaulted here at n = 21,711 (twice, same instruction); torch's
        # LAPACK (MKL) eigvalsh in float64 handles it (~7.6 GB: the matrix and LAPACK's copy).
        import torch

        ft = torch.from_numpy(np.ascontiguousarray(f, dtype=np.float64))
        sq = (ft * ft).sum(1)
        a = ft @ ft.T
        a.mul_(-2.0).add_(sq[:, None]).add_(sq[None, :]).clamp_(min=0.0).mul_(-gamma).exp_()
        a.fill_diagonal_(1.0)
        sv = torch.linalg.eigvalsh(a).abs().numpy()
        del a
    s1 = float(sv.max())
    return int((sv >= eps * s1).sum()), s1, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=21711)
    ap.add_argument("--d", type=int, default=256)
    ap.add_argument("--kind", default="traj")
    ap.add_argument("--k", type=int, default=256)
    ap.add_argument("--alpha", type=float, nargs="+", default=[1.0, 4.0])
    ap.add_argument("--validate", type=int, nargs="*", default=[], help="moderate sizes compared with eigvalsh")
    ap.add_argument("--exact", action="store_true", help="also eigvalsh at full n (minutes, ~3.8 GB)")
    ap.add_argument("--skip-infoq", action="store_true")
    ap.add_argument("--float64", action="store_true", help="also the float64 inertia path at full n")
    args = ap.parse_args(argv)

    for m in args.validate:
        _, fm = make_features(args.kind, m, args.d, seed=1)
        r_exact, _, t_exact = exact_rank(fm)
        for dt in (np.float32, np.float64):
            res = measure_rank(fm, method="inertia", dtype=dt)
            emit(bench="infoq_validate", kind=args.kind, n=m, dtype=np.dtype(dt).name, rank=res["rank"],
                 exact_rank=r_exact, rel_error=abs(res["rank"] - r_exact) / r_exact, seconds=res["seconds"],
                 exact_seconds=round(t_exact, 2), load=load_average())

    pos, f = make_features(args.kind, args.n, args.d)
    rank32 = None
    if not args.skip_infoq:
        g0 = sgemm_gflops()
        res = measure_rank(f)  # auto: float32 inertia at this size
        g1 = sgemm_gflops()
        rank32 = res["rank"]
        block = 512
        gemm_flops = args.n**3 / 3 + args.n**2 * block + args.n**2 * args.d
        emit(bench="infoq", kind=args.kind, n=args.n, d=args.d, method="auto", **res, load=load_average(),
             sgemm_gflops_before=round(g0, 1), sgemm_gflops_after=round(g1, 1), gemm_flops=gemm_flops,
             achieved_gflops=round(gemm_flops / res["seconds"] / 1e9, 1))
        if args.float64:
            res64 = measure_rank(f, method="inertia", dtype=np.float64)
            emit(bench="infoq", kind=args.kind, n=args.n, d=args.d, method="inertia-float64", **res64,
                 rank_diff_vs_auto=res64["rank"] - rank32, load=load_average())

    rng = np.random.default_rng(0)
    g_rand = float(np.mean([sample_diversity(pos, f, rng.choice(args.n, args.k, replace=False)) for _ in range(5)]))
    for alpha in args.alpha:
        t0 = time.perf_counter()
        idx = greedy_select(pos, f, args.k, alpha, seed=0)
        dt = time.perf_counter() - t0
        emit(bench="greedy_select", n=args.n, d=args.d, k=args.k, alpha=alpha, seconds=round(dt, 3),
             g_greedy=round(sample_diversity(pos, f, idx), 3), g_random_mean5=round(g_rand, 3), load=load_average())

    if args.exact:
        r_exact, s1, t_exact = exact_rank(f)
        emit(bench="infoq_exact", kind=args.kind, n=args.n, exact_rank=r_exact, sigma1=s1, seconds=round(t_exact, 1),
             inertia_rank=rank32, rel_error=None if rank32 is None else abs(rank32 - r_exact) / r_exact,
             load=load_average())
    return 0


if __name__ == "__main__":
    sys.exit(main())
