"""Argument groups and config assembly shared by the training commands."""

from __future__ import annotations

import argparse

from ..config import RunConfig, load_config, merge_dicts, read_yaml, resolve_config_file


def add_run_arguments(parser: argparse.ArgumentParser, method: bool = True) -> None:
    parser.add_argument("--protocol", required=True,
                        help="protocol YAML (a path, or a shipped name such as seq1)")
    parser.add_argument("--data-root", default=None,
                        help="folder the protocol's paths are relative to (default: the protocol's own)")
    parser.add_argument("--backbone", default="minkloc3d", help="pointnetvlad | minkloc3d | patchaugnet")
    if method:
        parser.add_argument("--method", default="ft", help="ft | incloud | ccl | joint | lifelongpr")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--config", default=None, help="an extra YAML merged over the method's defaults")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override any setting, e.g. --set train.epochs=5 (repeatable)")
    parser.add_argument("--seed", type=int, default=None)
    add_device_argument(parser, default=None)
    parser.add_argument("--precision", default=None, choices=["fp32", "bf16", "auto"])
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def add_device_argument(parser: argparse.ArgumentParser, default: str | None = "auto") -> None:
    """``--device``, the same for every command that runs a model."""
    from ..engine.devices import DEVICE_HELP

    parser.add_argument("--device", default=default, help=DEVICE_HELP)


def assemble_config(args: argparse.Namespace, method: str) -> RunConfig:
    """Defaults < configs/backbones/<b>.yaml < configs/methods/<m>.yaml < --config (and its
    ``per_method.<m>`` section) < flags < --set."""
    from ..engine.runner import method_names
    from ..errors import ConfigError
    from ..models.registry import MODEL_NAMES

    if method not in method_names():
        raise ConfigError(f"--method {method!r}: unknown method (valid: {', '.join(method_names())})")
    if args.backbone not in MODEL_NAMES:
        raise ConfigError(f"--backbone {args.backbone!r}: unknown backbone (valid: {', '.join(MODEL_NAMES)})")
    data: dict = {}
    data = merge_dicts(data, read_yaml(resolve_config_file(args.backbone, "backbones")))
    data = merge_dicts(data, read_yaml(resolve_config_file(method, "methods")))
    if args.config:
        extra = read_yaml(args.config)
        # an experiment file may hold settings for only some methods under `per_method: {name: {...}}`
        per_method = extra.pop("per_method", None) or {}
        if not isinstance(per_method, dict):
            raise ConfigError(f"{args.config}: per_method: expected a mapping of method name to settings")
        data = merge_dicts(data, extra)
        data = merge_dicts(data, per_method.get(method) or {})
    data["protocol"] = args.protocol
    if args.data_root:
        data["data_root"] = args.data_root
    if args.seed is not None:
        data["seed"] = args.seed
    if args.device is not None:
        data["device"] = args.device
    if args.precision is not None:
        data.setdefault("train", {})["precision"] = args.precision
    return load_config(None, overrides=args.overrides, base=data)


def announce_finished(runner, out, what: str = "run") -> None:
    """Check the stored configuration first (a finished run of another configuration is an error,
    never silently reused), then say when ``out`` is finished and will only be read back."""
    runner.check_same_config()
    if runner.status() == "finished":
        print(f"{out}: finished {what}, skipped (delete it to run again)")
