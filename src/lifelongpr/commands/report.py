"""``lifelongpr report RUN_DIR... --out DIR``: comparison tables with intervals and paired tests,
summary.json and plots over finished runs."""

from __future__ import annotations

import argparse
import sys

HELP = "compare run directories: tables, recall-matrix heatmaps, recall over stages"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR",
                        help="run folder holding results.json, or a folder of such run folders")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="folder for comparison.md/.csv, summary.json and the PNG figures (created if needed)")
    parser.add_argument("--forgetting", choices=("paper", "published"), default="paper",
                        help="F column by the paper's formula (default) or as the public metric code")


def run(args: argparse.Namespace) -> int:
    from ..evaluation.report import write_report

    table = write_report(args.run_dirs, args.out, forgetting=args.forgetting)
    sys.stdout.write(table)
    print(f"report written to {args.out}", file=sys.stderr)
    return 0
