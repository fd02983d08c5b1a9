"""``lifelongpr demo``: the main job, end to end with no arguments.

Generates ``synth-seq1`` at the demo scale, runs FT, InCloud and LifelongPR on MinkLoc3D, prints
the comparison table and writes the recall-matrix heatmaps. Settings: configs/experiments/demo.yaml.
The methods whose first stage is plain training share one base model (the first one's
``stage_0.pt``), as the paper starts every method from one backbone trained on Oxford.
Every step is resumable: run it again to continue an interrupted demo.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ._common import add_device_argument


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="lifelongpr-demo", help="output folder (default ./lifelongpr-demo)")
    parser.add_argument("--config", default=None, help="demo settings YAML (default: the shipped demo.yaml)")
    parser.add_argument("--methods", default=None, help="comma-separated methods (default from the config)")
    add_device_argument(parser)
    parser.add_argument("--quiet", action="store_true")


def run(args) -> int:
    from ..config import read_yaml, resolve_config_file
    from ..data.synth import generate_protocol
    from ..evaluation.report import write_report
    from ._common import assemble_config

    settings = read_yaml(args.config or resolve_config_file("demo", "experiments"))
    out = Path(args.out)
    started = time.perf_counter()
    data_dir = out / "data"
    print(f"[demo] generating {settings['protocol']} ({settings['scale']} scale) in {data_dir}")
    summary = generate_protocol(settings["protocol"], data_dir, scale=settings["scale"],
                                seed=int(settings.get("seed", 0)), progress=not args.quiet)
    protocol_path = summary["path"]
    methods = args.methods.split(",") if args.methods else list(settings["methods"])
    run_dirs = []
    from ..engine.runner import LifelongRun
    from ..strategies import STRATEGIES

    # the methods whose first stage is plain training start from one base model, trained by the
    # first of them (as the paper starts every method from one Oxford-trained backbone)
    base_model = None
    for method in methods:
        ns = argparse.Namespace(protocol=str(protocol_path), data_root=None, backbone=settings["backbone"],
                                out=str(out / "runs" / method), config=None,
                                overrides=list(settings.get("overrides", []))
                                + list((settings.get("method_overrides") or {}).get(method, [])),
                                seed=int(settings.get("seed", 0)), device=args.device, precision=None)
        strategy = STRATEGIES.get(method)  # an unknown method is reported by assemble_config
        shares_base = strategy is not None and strategy.plain_first_stage
        if shares_base and base_model is not None:
            ns.overrides.append(f"base_model={base_model}")
        run = LifelongRun(assemble_config(ns, method), ns.out, progress=not args.quiet)
        print(f"[demo] {method}: training on {' -> '.join(run.protocol.names)}"
              + (f" (first stage: {method if base_model is None else 'the shared base model'})"
                 if shares_base else ""))
        run.run()
        if shares_base and base_model is None:
            base_model = str(Path(ns.out) / "stage_0.pt")
        run_dirs.append(ns.out)
    table = write_report(run_dirs, out / "report")
    print(table)
    print(f"[demo] report, heatmaps and plots in {out / 'report'}; runs in {out / 'runs'} "
          f"({time.perf_counter() - started:.0f} s)")
    return 0
