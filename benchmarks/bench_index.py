"""Build time, query latency and recall@1 against exact search of the deployment place index.

    python benchmarks/bench_index.py                    # maps of 10k and 100k x 256, 200 queries
    python benchmarks/bench_index.py --sizes 10000 --queries 500 --threads 2

One JSON line per (map size, search structure) on stdout. Descriptors are synthetic: L2-normalised
256-d vectors smooth along a random-walk route (consecutive submaps alike) plus noise, the map's
places revisited by queries with fresh noise. ``exact`` is the index's own float32 search with
float64 distances (the reference for recall@1); ``flat``, ``hnsw`` and ``ivf`` are faiss (when
installed); ``per-call`` is what ``PlaceIndex.search`` did before the index was built once: the
map converted to float64, checked and (with faiss installed) indexed again on every query.
Latency is one query at a time, as a robot asks (median and 95th percentile, milliseconds).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _pin_threads(argv: list[str]) -> None:
    """``--threads N``: size the BLAS / OpenMP pools before numpy starts them (oversubscribed pools
    on a shared machine make a 10k x 256 product 20x slower)."""
    if "--threads" in argv:
        n = argv[argv.index("--threads") + 1]
        if n.isdigit() and int(n) > 0:
            for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ[var] = n


_pin_threads(sys.argv)

import numpy as np  # noqa: E402 - after the thread pools are sized


def make_map(n: int, d: int, queries: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(map descriptors (n, d) float32, positions (n, 2), query descriptors (queries, d))."""
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.standard_normal((n, 2)) * 3.0, axis=0)
    w = rng.standard_normal((2, d)) / 50.0
    phase = rng.uniform(0, 2 * np.pi, d)
    clean = np.cos(pos @ w + phase)
    desc = clean + 0.3 * rng.standard_normal((n, d))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    picks = rng.integers(0, n, queries)
    q = clean[picks] + 0.3 * rng.standard_normal((queries, d))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return desc.astype(np.float32), pos, q.astype(np.float32)


def latencies(search, queries: np.ndarray) -> tuple[list[int], np.ndarray]:
    times, top = [], []
    for q in queries:
        started = time.perf_counter()
        top.append(int(search(q[None])))
        times.append((time.perf_counter() - started) * 1000.0)
    return top, np.asarray(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    parser.add_argument("--dim", type=int, default=256)
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--per-call-queries", type=int, default=20,
                        help="queries timed on the old per-call path (slow)")
    parser.add_argument("--threads", type=int, default=0, help="torch / faiss threads (0: default)")
    args = parser.parse_args()

    import torch

    from lifelongpr.evaluation import nearest_neighbours
    from lifelongpr.inference import PlaceIndex
    from lifelongpr.inference.index import faiss_module

    faiss = faiss_module()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
        if faiss is not None:
            faiss.omp_set_num_threads(args.threads)
    kinds = ["exact"] + (["flat", "hnsw", "ivf"] if faiss is not None else [])
    for n in args.sizes:
        desc, pos, queries = make_map(n, args.dim, args.queries)
        paths = [f"submap/{i}.bin" for i in range(n)]
        reference = None
        for kind in kinds:
            started = time.perf_counter()
            index = PlaceIndex.build(desc, paths, pos, kind=kind)
            build_s = time.perf_counter() - started
            top, ms = latencies(lambda q, index=index: index.neighbours(q, 1)[1][0, 0], queries)
            if reference is None:
                reference = np.asarray(top)
            record = {"map": n, "dim": args.dim, "kind": kind, "build_s": round(build_s, 3),
                      "query_ms_median": round(float(np.median(ms)), 3),
                      "query_ms_p95": round(float(np.percentile(ms, 95)), 3),
                      "recall@1_vs_exact": round(float((np.asarray(top) == reference).mean()), 4),
                      "queries": len(top), "faiss_settings": index.faiss_settings if kind != "exact" else None}
            print(json.dumps(record), flush=True)
        m = min(args.per_call_queries, len(queries))
        backend = "faiss" if faiss is not None else "torch"
        top, ms = latencies(lambda q: nearest_neighbours(desc, q, 1, backend=backend)[1][0, 0], queries[:m])
        print(json.dumps({"map": n, "dim": args.dim, "kind": f"per-call ({backend})", "build_s": 0.0,
                          "query_ms_median": round(float(np.median(ms)), 3),
                          "query_ms_p95": round(float(np.percentile(ms, 95)), 3),
                          "recall@1_vs_exact": round(float((np.asarray(top) == reference[:m]).mean()), 4),
                          "queries": m}), flush=True)


if __name__ == "__main__":
    main()
