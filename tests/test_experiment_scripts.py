"""The batch scripts' choice of a shared base model (experiments/base_model.sh)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "base_model.sh"


def _shared(run: Path, *bases: Path) -> list[str]:
    # the helper calls `python`: the interpreter running the tests stands in for it
    bindir = run.parent / "bin"
    bindir.mkdir(exist_ok=True)
    if not (bindir / "python").exists():
        (bindir / "python").symlink_to(sys.executable)
    out = subprocess.run(
        ["bash", "-c", f'. "{SCRIPT}"; shared_base "$@"; printf "%s\\n" "${{shared[@]}}"',
         "bash", str(run), *map(str, bases)],
        check=True, capture_output=True, text=True, env={**os.environ, "PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}"})
    return [line for line in out.stdout.splitlines() if line]


def test_a_run_shares_the_base_when_it_exists_and_keeps_what_it_recorded(tmp_path):
    run, base = tmp_path / "incloud-seed0", tmp_path / "ft-seed0" / "stage_0.pt"
    # a new run without the base (a new machine: the committed FT run holds no checkpoint)
    assert _shared(run, base) == []
    base.parent.mkdir()
    base.write_bytes(b"x")
    assert _shared(run, base) == ["--set", f"base_model={base}"]
    # a run already started keeps its recorded choice, whether the base exists or not
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"config": {"base_model": None}}))
    assert _shared(run, base) == []
    (run / "config.json").write_text(json.dumps({"config": {"base_model": "results/x/stage_0.pt"}}))
    base.unlink()
    assert _shared(run, base) == ["--set", "base_model=results/x/stage_0.pt"]


def test_a_missing_base_falls_back_to_the_first_sibling_that_has_one(tmp_path):
    out = subprocess.run(["bash", "-c", f'. "{SCRIPT}"; plain_bases "$1" 3', "bash", str(tmp_path)],
                         check=True, capture_output=True, text=True).stdout.split()
    assert out == [str(tmp_path / f"{m}-seed3" / "stage_0.pt") for m in ("ft", "incloud", "joint", "lifelongpr")]
    bases = [Path(p) for p in out]
    run = tmp_path / "lifelongpr-seed3"
    assert _shared(run, *bases) == []
    for base in bases[2:]:  # joint's and lifelongpr's, not ft's or incloud's
        base.parent.mkdir()
        base.write_bytes(b"x")
    assert _shared(run, *bases) == ["--set", f"base_model={bases[2]}"]
    bases[0].parent.mkdir()
    bases[0].write_bytes(b"x")
    assert _shared(run, *bases) == ["--set", f"base_model={bases[0]}"]


def test_bases_of_the_other_sequence_are_offered_only_when_they_record_their_data(tmp_path):
    torch = __import__("pytest").importorskip("torch")
    bindir = tmp_path / "bin"
    bindir.mkdir()
    # a wrapper, not a link: a link to a virtual environment's interpreter would leave the
    # environment (and its torch) behind
    (bindir / "python").write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    (bindir / "python").chmod(0o755)
    for method, state in (("ft", {"kind": "model"}), ("incloud", {"kind": "model", "data": {"oxford": "ab"}})):
        path = tmp_path / "synth-seq2" / f"{method}-seed1" / "stage_0.pt"
        path.parent.mkdir(parents=True)
        torch.save(state, path)

    def offered(protocol: str) -> list[str]:
        return subprocess.run(["bash", "-c", f'. "{SCRIPT}"; other_bases "$1" "$2" 1', "bash", str(tmp_path), protocol],
                              check=True, capture_output=True, text=True,
                              env={**os.environ, "PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}"}).stdout.split()

    # the FT file records no digest (an older model file): not offered; the InCloud one is
    assert offered("synth-seq1") == [str(tmp_path / "synth-seq2" / "incloud-seed1" / "stage_0.pt")]
    assert offered("synth-seq2") == []  # its own sequence's bases come from plain_bases


def test_every_batch_script_parses():
    for script in sorted(SCRIPT.parent.glob("*.sh")):
        done = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
        assert done.returncode == 0, f"{script.name}: {done.stderr}"
