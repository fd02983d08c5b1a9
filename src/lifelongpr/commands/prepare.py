"""``lifelongpr prepare``: raw runs (submaps + CSV) -> training tuples and evaluation sets."""

from __future__ import annotations

import argparse

HELP = "build training tuples and evaluation sets from raw runs (submaps + CSV)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--runs", nargs="+", metavar="DIR",
                        help="run folders, each a CSV (timestamp,northing,easting) + a folder of submaps")
    source.add_argument("--runs-root", metavar="DIR", help="a folder whose sub-folders are the runs")
    parser.add_argument("--out", required=True, metavar="DIR", help="folder the pickles are written to")
    parser.add_argument("--pos", type=float, default=10.0, help="positive radius in metres (default 10)")
    parser.add_argument("--neg", type=float, default=50.0,
                        help="non-negative radius in metres (default 50)")
    parser.add_argument("--true-neighbour", type=float, default=25.0,
                        help="true-neighbour radius of multi-session evaluation in metres (default 25)")
    parser.add_argument("--test-region", action="append", default=[], metavar="N,E,HALF_WIDTH",
                        help="test rectangle +-HALF_WIDTH m around (northing N, easting E); repeatable")
    parser.add_argument("--mode", choices=("multi-session", "single-session"), default="multi-session")
    parser.add_argument("--eval-runs", nargs="+", metavar="NAME",
                        help="run folder names used for evaluation (multi-session default: all; "
                             "single-session: required, the other runs train)")
    parser.add_argument("--database", dest="database_scope", choices=("test-region", "all"),
                        default="test-region",
                        help="multi-session database: submaps inside the test regions (default) or "
                             "whole runs (PointNetVLAD)")
    parser.add_argument("--root", metavar="DIR",
                        help="folder the pickled paths are relative to (default: --out when the runs "
                             "lie inside it, else absolute paths)")
    parser.add_argument("--csv", dest="csv_name", metavar="NAME", help="CSV file name inside each run")
    parser.add_argument("--submaps", metavar="NAME", help="submap folder name inside each run")
    parser.add_argument("--timestamp-unit", choices=("auto", "s", "ms", "us", "ns"), default="auto",
                        help="unit of the CSV timestamps (single-session times are stored in seconds)")
    parser.add_argument("--validate-clouds", action="store_true",
                        help="read every submap to check its format (slower)")
    parser.add_argument("--negatives", choices=("auto", "always", "never"), default="auto",
                        help="store PointNetVLAD 'negatives' lists (n^2 integers): auto = only up to "
                             "5000 tuples (non_negatives are always stored)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output pickles")


def run(args: argparse.Namespace) -> int:
    from ..data.prepare import list_runs, parse_test_region, prepare

    runs = args.runs if args.runs else list_runs(args.runs_root)
    regions = [parse_test_region(text) for text in args.test_region]
    summary = prepare(runs, args.out, pos=args.pos, neg=args.neg, true_neighbour=args.true_neighbour,
                      test_regions=regions, mode=args.mode, eval_runs=args.eval_runs,
                      database_scope=args.database_scope, root=args.root, csv_name=args.csv_name,
                      submaps=args.submaps, timestamp_unit=args.timestamp_unit,
                      validate_clouds=args.validate_clouds, overwrite=args.overwrite,
                      negatives=args.negatives)
    if args.quiet:
        return 0
    print(f"prepared {len(summary['runs'])} runs: {summary['training_tuples']} training tuples "
          f"({summary['training_dropped']} submaps without positives dropped"
          f"{'' if summary['negatives_written'] else '; negatives lists not stored'})")
    for entry in summary["evaluation"]:
        queries = f", {entry['queries']} queries" if entry["queries"] is not None else ""
        print(f"  evaluation {entry['database']}: {entry['database_submaps']} database submaps{queries}")
    where = summary["root"] or "absolute paths"
    print(f"paths in the pickles are relative to: {where}")
    for path in summary["files"]:
        print(f"wrote {path}")
    return 0
