"""Synthetic benchmark speed, ground-removal quality and domain shift; one JSON line per measurement.

    python benchmarks/bench_synth.py [--submaps 60] [--casters embree,numpy] [--shift DATA_ROOT]

- ``speed``: submaps per minute of one process (render + write of a submap, the world and the
  caster of the run built beforehand and reported apart), per domain and caster; ``x2_cores`` is
  the throughput of two such processes (the submaps are independent), measured by running two.
- ``ground``: precision / recall of the ground removal against the caster's labels.
- ``shift`` (with a data root from ``lifelongpr generate``): BEV-descriptor Recall@1, in-domain
  (diagonal) vs cross-domain (standardisation fitted on another domain).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import tempfile
import time
from pathlib import Path

from lifelongpr.data import synth
from lifelongpr.data.synth.generate import _write_cloud, plan_domain, render_submap
from lifelongpr.data.synth.raycast import make_caster


def _measure(domain: str, caster: str, submaps: int, seed: int = 0) -> dict:
    plan = plan_domain(domain, "small", seed)
    run = plan.runs[0]
    t = time.perf_counter()
    c = make_caster(run.world.session(run.index), caster)
    setup = time.perf_counter() - t
    stats = dict(removed_ground=0, removed_other=0, kept_ground=0, kept_other=0)
    n = min(submaps, len(run.s))
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        cpu = time.process_time()
        for k in range(n):
            cloud, st = render_submap(plan.spec, run, k, c, seed)
            _write_cloud(Path(tmp) / f"{k}{plan.spec.extension}", cloud, plan.spec.extension)
            for key in stats:
                stats[key] += st[key]
        elapsed = time.perf_counter() - t
        cpu = time.process_time() - cpu
    return {"n": n, "elapsed_s": elapsed, "cpu_s": cpu, "setup_s": setup, "stats": stats}


def _worker(args):
    return _measure(*args)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--submaps", type=int, default=40)
    ap.add_argument("--domains", default=",".join(synth.DOMAINS))
    ap.add_argument("--casters", default="embree,numpy")
    ap.add_argument("--numpy-submaps", type=int, default=4)
    ap.add_argument("--two-processes", action="store_true",
                    help="also measure two processes side by side (2 cores)")
    ap.add_argument("--shift", help="data root for the domain-shift matrix")
    args = ap.parse_args()
    for caster in args.casters.split(","):
        for domain in args.domains.split(","):
            n = args.submaps if caster != "numpy" else args.numpy_submaps
            r = _measure(domain, caster, n)
            st = r["stats"]
            removed = st["removed_ground"] + st["removed_other"]
            ground = st["removed_ground"] + st["kept_ground"]
            line = {"bench": "synth_speed", "domain": domain, "caster": caster,
                    "submaps": r["n"], "submaps_per_min": round(60 * r["n"] / r["elapsed_s"], 1),
                    "submaps_per_cpu_min": round(60 * r["n"] / r["cpu_s"], 1),
                    "caster_setup_s": round(r["setup_s"], 3),
                    "ground_precision": round(st["removed_ground"] / max(removed, 1), 4),
                    "ground_recall": round(st["removed_ground"] / max(ground, 1), 4)}
            if args.two_processes and caster != "numpy":
                ctx = mp.get_context("fork")
                t = time.perf_counter()
                with ctx.Pool(2) as pool:
                    res = pool.map(_worker, [(domain, caster, n, 0), (domain, caster, n, 1)])
                wall = time.perf_counter() - t
                line["submaps_per_min_2proc_wall"] = round(60 * sum(x["n"] for x in res) / wall, 1)
                line["submaps_per_min_2proc"] = round(
                    sum(60 * x["n"] / x["elapsed_s"] for x in res), 1)
            print(json.dumps(line), flush=True)
    if args.shift:
        root = Path(args.shift)
        domains = [d for d in synth.DOMAINS if (root / d / "training_queries.pickle").is_file()]
        result = synth.domain_shift_matrix(root, domains)
        print(json.dumps({"bench": "synth_domain_shift", **result}), flush=True)


if __name__ == "__main__":
    main()
