"""``lifelongpr query``: recognise the place of a cloud with a trained model and a map."""

from __future__ import annotations

import json
from pathlib import Path

from ._common import add_device_argument


def add_arguments(parser) -> None:
    parser.add_argument("--ckpt", required=True, help="a run's model.pt")
    parser.add_argument("--map", required=True,
                        help="an evaluation database pickle, or a place index (.npz) saved with --save-index")
    parser.add_argument("--root", default=None, help="folder the map pickle's submap paths are relative to")
    parser.add_argument("--run", type=int, default=None, help="use only this run of the database pickle")
    parser.add_argument("--save-index", default=None, help="write the map's descriptors to this .npz")
    parser.add_argument("--cloud", action="append", default=[], help="cloud file to recognise (repeatable)")
    parser.add_argument("-k", type=int, default=5, help="number of places to return")
    add_device_argument(parser)


def run(args) -> int:
    from ..inference import PlaceIndex, PlaceRecognizer

    recognizer = PlaceRecognizer(args.ckpt, device=args.device)
    if args.map.endswith(".npz"):
        recognizer.index = PlaceIndex.load(args.map)
    else:
        recognizer.build_map_from_pickle(args.map, root=args.root, run=args.run)
    if args.save_index:
        recognizer.index.save(args.save_index)
    for cloud in args.cloud:
        print(json.dumps({"cloud": str(Path(cloud)), "places": recognizer.recognise(cloud, args.k)}))
    return 0
