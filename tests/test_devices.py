import argparse

import pytest
import torch

from lifelongpr.commands._common import add_run_arguments, assemble_config
from lifelongpr.engine import devices
from lifelongpr.errors import ConfigError


def shipped_config(*argv):
    parser = argparse.ArgumentParser()
    add_run_arguments(parser)
    return assemble_config(parser.parse_args(["--protocol", "seq1", "--out", "x", *argv]), "ft")


def test_auto_precision_follows_the_hardware(monkeypatch):
    cpu = torch.device("cpu")
    monkeypatch.setattr(devices, "cpu_has_bf16_matmul", lambda: True)
    assert devices.resolve_precision("auto", cpu) == "bf16"
    monkeypatch.setattr(devices, "cpu_has_bf16_matmul", lambda: False)
    assert devices.resolve_precision("auto", cpu) == "fp32"
    assert devices.resolve_precision("bf16", cpu) == "bf16"  # asked for explicitly: kept
    with pytest.raises(ConfigError, match="fp16"):
        devices.resolve_precision("fp16", cpu)


def test_shipped_precision_per_backbone():
    # bf16 is the default only where it was measured faster with recall kept (the backbone files)
    assert shipped_config("--backbone", "pointnetvlad").train.precision == "auto"
    assert shipped_config("--backbone", "patchaugnet").train.precision == "auto"
    assert shipped_config("--backbone", "minkloc3d").train.precision == "fp32"
    assert shipped_config("--backbone", "pointnetvlad", "--precision", "fp32").train.precision == "fp32"
