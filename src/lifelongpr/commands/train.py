"""``lifelongpr train``: train a backbone on one environment (a one-stage run of ``ft``)."""

from __future__ import annotations

import json

from ._common import add_run_arguments, assemble_config


def add_arguments(parser) -> None:
    add_run_arguments(parser, method=False)
    parser.add_argument("--env", required=True, help="the protocol's environment to train on")


def run(args) -> int:
    from ..engine.runner import LifelongRun

    cfg = assemble_config(args, "ft")
    runner = LifelongRun(cfg, args.out, environments=[args.env], progress=not args.quiet)
    runner.check_same_config()  # a finished training of another configuration is an error, not reused
    if runner.status() == "finished":
        print(f"{args.out}: finished training, skipped (delete it to train again)")
    results = runner.run()
    row = results["stages"][-1]
    print(json.dumps({"environment": args.env, "recall@1": row["recall@1"][args.env],
                      "recall@1%": row["recall@1%"][args.env],
                      "model": str(runner.out / "model.pt"), "seconds": results["seconds"]}))
    return 0
