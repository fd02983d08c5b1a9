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
    parser.add_argument("--plot", default=None, metavar="OUT.png",
                        help="draw the query and its top-k places in bird's-eye view (one --cloud)")
    parser.add_argument("--position", type=float, nargs=2, default=None, metavar=("NORTHING", "EASTING"),
                        help="the query's true position: --plot then marks each place a true "
                             "neighbour or not")
    parser.add_argument("--radius", type=float, default=25.0,
                        help="true-neighbour radius in metres for --plot (default 25)")
    add_device_argument(parser)


def run(args) -> int:
    from ..data.clouds import read_submap
    from ..errors import LifelongPRError
    from ..inference import PlaceIndex, PlaceRecognizer

    if args.plot is not None:  # refused before the model and the map are loaded
        plot = Path(args.plot)
        if not plot.parent.is_dir():
            raise LifelongPRError(f"--plot {plot}: folder {plot.parent} does not exist")
        if len(args.cloud) != 1:
            raise LifelongPRError(f"--plot draws one query: give exactly one --cloud (got {len(args.cloud)})")
    # every query cloud is read (and a raw or metric one refused) before anything is written
    clouds = [(str(Path(cloud)), read_submap(cloud)) for cloud in args.cloud]
    recognizer = PlaceRecognizer(args.ckpt, device=args.device)
    if args.map.endswith(".npz"):
        recognizer.index = PlaceIndex.load(args.map)
    else:
        recognizer.build_map_from_pickle(args.map, root=args.root, run=args.run,
                                         progress=None if args.quiet else "map")
    if args.save_index:
        recognizer.index.save(args.save_index)
    for name, cloud in clouds:
        places = recognizer.recognise(cloud, args.k)
        answer = {"cloud": name, "places": places}
        if args.plot is not None:
            from ..inference.plot import plot_retrieval

            answer["plot"] = str(plot_retrieval(cloud, places, args.plot, args.position,
                                                args.radius, query_name=Path(name).name))
        print(json.dumps(answer))
    return 0
