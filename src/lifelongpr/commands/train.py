"""``lifelongpr train``: train a backbone on one environment (a one-stage run of ``ft``)."""

from __future__ import annotations

import json

from ._common import add_run_arguments, announce_finished, assemble_config, lifelong_run


def add_arguments(parser) -> None:
    add_run_arguments(parser, method=False)
    parser.add_argument("--env", required=True, help="the protocol's environment to train on")


def run(args) -> int:
    cfg = assemble_config(args, "ft")
    with lifelong_run(args, cfg, environments=[args.env]) as runner:
        if runner.dist.is_main:
            announce_finished(runner, args.out, "training")
        results = runner.run()
        if runner.dist.is_main:
            row = results["stages"][-1]
            print(json.dumps({"environment": args.env, "recall@1": row["recall@1"][args.env],
                              "recall@1%": row["recall@1%"][args.env],
                              "model": str(runner.out / "model.pt"), "seconds": results["seconds"]}))
    return 0
