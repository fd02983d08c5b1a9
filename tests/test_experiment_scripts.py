"""The batch scripts' choice of a shared base model (experiments/base_model.sh)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "base_model.sh"


def _python_env(where: Path) -> dict:
    # the helpers call `python`: the interpreter running the tests stands in for it
    bindir = where / "bin"
    bindir.mkdir(exist_ok=True)
    if not (bindir / "python").exists():
        (bindir / "python").symlink_to(sys.executable)
    return {**os.environ, "PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}"}


def _shared(run: Path, *bases: Path) -> list[str]:
    out = subprocess.run(
        ["bash", "-c", f'. "{SCRIPT}"; shared_base "$@"; printf "%s\\n" "${{shared[@]}}"',
         "bash", str(run), *map(str, bases)],
        check=True, capture_output=True, text=True, env=_python_env(run.parent))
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
    torch = pytest.importorskip("torch")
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


# A stand-in for the `lifelongpr` command: logs each call with its torch thread setting, keeps a
# count of the runs going at once (and its maximum), and writes a run's stage_0.pt first thing, as
# a real run writes it when its first stage ends. RUN_HOLD names an --out whose run
# waits for the --out named by RUN_AWAIT to start (so a batch that ran one run at a time would stop
# there, not pass), or with RUN_AWAIT_GONE for that run's process to have ended and been collected;
# RUN_FAIL names an --out whose run fails (at once, or once RUN_FAIL_AFTER's run has started).
FAKE_LIFELONGPR = r"""#!/usr/bin/env bash
set -eu
log=$FAKE_DIR/calls.log
if [ "$1" != run ]; then echo "$1" >> "$log"; echo "$*" >> "$FAKE_DIR/$1.args"; exit 0; fi
out="" prev=""
for arg in "$@"; do [ "$prev" = --out ] && out=$arg; prev=$arg; done
bump() {
  flock "$FAKE_DIR/lock" bash -c 'n=$(( $(cat "$1/running" 2>/dev/null || echo 0) + $2 )); echo $n > "$1/running"
    [ $n -le $(cat "$1/most" 2>/dev/null || echo 0) ] || echo $n > "$1/most"' bash "$FAKE_DIR" "$1"
}
mkdir -p "$out"
: > "$out/stage_0.pt"
bump 1
echo $$ > "$out/pid"
touch "$out/started"
echo "run $out threads=${OMP_NUM_THREADS:-unset} args=$*" >> "$log"
gone() { [ -e "$1/pid" ] && ! kill -0 "$(cat "$1/pid")" 2>/dev/null; }
if [ "$out" = "${RUN_HOLD:-}" ] && [ -n "${RUN_AWAIT:-}" ]; then
  for _ in $(seq 600); do [ -e "$RUN_AWAIT/started" ] && break; sleep 0.1; done
  [ -e "$RUN_AWAIT/started" ] || { bump -1; exit 7; }
fi
if [ "$out" = "${RUN_HOLD:-}" ] && [ -n "${RUN_AWAIT_GONE:-}" ]; then
  for _ in $(seq 600); do gone "$RUN_AWAIT_GONE" && break; sleep 0.1; done
  gone "$RUN_AWAIT_GONE" || { bump -1; exit 7; }
fi
if [ "$out" = "${RUN_FAIL:-}" ]; then
  # with RUN_FAIL_AFTER, it fails once that run has started (so that both were started)
  if [ -n "${RUN_FAIL_AFTER:-}" ]; then
    for _ in $(seq 600); do [ -e "$RUN_FAIL_AFTER/started" ] && break; sleep 0.1; done
  fi
  bump -1
  exit 3
fi
bump -1
echo "end $out" >> "$log"
"""


def _batch(tmp_path: Path, script: str, args: list[str], **env: str) -> tuple[subprocess.CompletedProcess, list[str]]:
    fake = tmp_path / "fake"
    fake.mkdir(exist_ok=True)
    (fake / "lifelongpr").write_text(FAKE_LIFELONGPR)
    (fake / "lifelongpr").chmod(0o755)
    # the caller's own thread and job settings stay out: each test sets what it checks
    inherited = {k: v for k, v in os.environ.items()
                 if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "JOBS", "THREADS")}
    done = subprocess.run(["bash", str(SCRIPT.parent / script), *args], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300,
                          env={**inherited, "PATH": f"{fake}{os.pathsep}{os.environ['PATH']}",
                               "FAKE_DIR": str(fake), **env})
    calls = (fake / "calls.log").read_text().splitlines() if (fake / "calls.log").exists() else []
    return done, calls


def test_jobs_run_the_batch_two_at_a_time_with_bases_shared_and_the_report_last(tmp_path):
    out = tmp_path / "h2h"
    seq = out / "synth-seq1"
    # FT's seed-0 run waits for seed 1's to start: one run at a time would stop there
    done, calls = _batch(tmp_path, "head_to_head.sh", [str(out), "0 1", "synth-seq1", "ft incloud"],
                         JOBS="2", THREADS="3", RUN_HOLD=str(seq / "ft-seed0"), RUN_AWAIT=str(seq / "ft-seed1"))
    assert done.returncode == 0, done.stderr
    runs = [c for c in calls if c.startswith("run ")]
    started = [c.split()[1] for c in runs]
    # each fake logs its start a moment after it is launched, so two launched together may log
    # in either order: FT's two first, InCloud's two after
    assert sorted(started[:2]) == [str(seq / f"ft-seed{s}") for s in (0, 1)]
    assert sorted(started[2:]) == [str(seq / f"incloud-seed{s}") for s in (0, 1)]
    assert all("threads=3" in c for c in runs)
    assert int((tmp_path / "fake" / "most").read_text()) == 2
    # each InCloud run loads its seed's FT first stage, chosen when it started
    for seed in (0, 1):
        line = next(c for c in runs if c.split()[1].endswith(f"incloud-seed{seed}"))
        assert f"--set base_model={seq}/ft-seed{seed}/stage_0.pt" in line
    assert "base_model" not in " ".join(c for c in runs if "/ft-seed" in c.split()[1])
    # generate first, the report after every run has ended
    assert calls[0] == "generate" and calls[-1] == "report"
    assert sum(c.startswith("end ") for c in calls[:-1]) == 4


def test_ccl_rows_run_at_the_stepped_down_rate_in_the_release_batch_under_their_own_label(tmp_path):
    # its loss turned non-finite at the setting's train.lr_scale 10, then at 3: every CCL run of
    # the batch takes 1, and its release's batch of 32, and its folder and label say so, so that
    # no run of another rate or batch is resumed or reported as the same row
    out = tmp_path / "h2h"
    done, calls = _batch(tmp_path, "head_to_head.sh", [str(out), "0 1", "synth-seq1", "ft ccl"])
    assert done.returncode == 0, done.stderr
    runs = {c.split()[1]: c for c in calls if c.startswith("run ")}
    seq = out / "synth-seq1"
    assert sorted(runs) == sorted(str(seq / f"{row}-seed{s}") for row in ("ft", "ccl-lr1-b32") for s in (0, 1))
    for seed in (0, 1):
        line = runs[str(seq / f"ccl-lr1-b32-seed{seed}")]
        assert "--method ccl " in line
        assert ("--set train.lr_scale=1 --set train.batch_size=32 --set train.batch_size_limit=32 "
                "--set name=ccl-lr1-b32") in line
        assert "base_model" not in line  # its first stage is its own (contrastive)
        ft = runs[str(seq / f"ft-seed{seed}")]
        assert "lr_scale" not in ft and "batch_size" not in ft  # the setting's, for every other method


def test_a_failed_job_stops_new_starts_and_the_batch_but_not_the_runs_going(tmp_path):
    out = tmp_path / "tau"
    # seed 0's run fails while seed 1's goes on (until the failed process is gone)
    done, calls = _batch(tmp_path, "tau_sweep.sh", [str(out), "0 1"], JOBS="2",
                         RUN_FAIL=str(out / "tau-0.5-seed0"), RUN_FAIL_AFTER=str(out / "tau-0.5-seed1"),
                         RUN_HOLD=str(out / "tau-0.5-seed1"), RUN_AWAIT_GONE=str(out / "tau-0.5-seed0"))
    assert done.returncode == 1
    assert "failed" in done.stderr
    started = [c.split()[1] for c in calls if c.startswith("run ")]
    # the slot the failed run freed is not used: no run starts after it
    assert sorted(started) == [str(out / "tau-0.5-seed0"), str(out / "tau-0.5-seed1")]  # (either order)
    assert calls[-1] == f"end {out / 'tau-0.5-seed1'}"  # the run going beside it finished
    assert "report" not in calls


def test_one_job_at_a_time_keeps_the_run_s_own_threads_and_stops_at_a_failure(tmp_path):
    out = tmp_path / "tau"
    done, calls = _batch(tmp_path, "tau_sweep.sh", [str(out), "0"], RUN_FAIL=str(out / "tau-1-seed0"))
    assert done.returncode != 0
    runs = [c for c in calls if c.startswith("run ")]
    assert [c.split()[1] for c in runs] == [str(out / "tau-0.5-seed0"), str(out / "tau-1-seed0")]
    assert all("threads=unset" in c for c in runs)
    assert f"--set base_model={out}/tau-0.5-seed0/stage_0.pt" in runs[1]


def test_bad_job_settings_are_refused_naming_them(tmp_path):
    for env, name in (({"JOBS": "0"}, "JOBS=0"), ({"JOBS": "two"}, "JOBS=two"), ({"THREADS": "-1"}, "THREADS=-1")):
        done, calls = _batch(tmp_path, "head_to_head.sh", [str(tmp_path / "h2h"), "0", "synth-seq1", "ft"], **env)
        assert done.returncode == 2 and name in done.stderr and "positive integer" in done.stderr
        assert calls == []


def test_every_sweep_runs_through_the_job_slots_and_reports_last(tmp_path):
    # script, its arguments, its runs of seed S (the base-training one first), the runs whose first
    # stage the later runs of the seed may load
    out = tmp_path / "out"
    rows = ["a-random-random", "b-random-greedy", "c-greedy-random", "d-greedy-greedy", "e-greedy-infoq"]
    cases = [
        ("ablations.sh", [str(out / "abl"), "0 1"],
         lambda s: [out / "abl" / f"{r}-seed{s}" for r in rows + ["f-full", "strategy-one-stage",
                                                                  "strategy-prompt-only", "diversity-spatial"]],
         # row (a)'s: every row of a seed, the full method's included, starts from its first stage
         lambda s: (out / "abl" / f"a-random-random-seed{s}",)),
        ("plus.sh", [str(out / "plus"), "0 1", "synth-seq2", "plus plus-pool"],
         lambda s: [out / "plus" / "synth-seq2" / f"{r}-seed{s}" for r in ("plus", "plus-pool")],
         lambda s: (out / "plus" / "synth-seq2" / f"plus-seed{s}",)),
        ("plus_validation.sh", [str(out / "val"), "0 1", "lifelongpr plus-infonce-0.3"],
         lambda s: [out / "val" / f"{r}-seed{s}" for r in ("lifelongpr", "plus-infonce-0.3")],
         lambda s: (out / "val" / f"lifelongpr-seed{s}",)),
    ]
    for script, args, expected, bases in cases:
        folder = tmp_path / script.removesuffix(".sh")  # a folder of its own: no base left by another
        folder.mkdir()
        # the first run of seed 0 waits for seed 1's to start: both bases exist before any other run
        done, calls = _batch(folder, script, args, JOBS="2", RUN_HOLD=str(expected(0)[0]),
                             RUN_AWAIT=str(expected(1)[0]))
        assert done.returncode == 0, f"{script}: {done.stderr}"
        runs = [c for c in calls if c.startswith("run ")]
        assert sorted(c.split()[1] for c in runs) == sorted(str(p) for s in (0, 1) for p in expected(s)), script
        assert {c.split()[1] for c in runs[:2]} == {str(expected(0)[0]), str(expected(1)[0])}, script
        assert calls[-1] == "report", script
        for seed in (0, 1):  # every later run loads its seed's base instead of training its own
            for c in runs:
                if c.split()[1] in map(str, expected(seed)[1:]):
                    assert any(f"--set base_model={b}/stage_0.pt" in c for b in bases(seed)), (script, c)


@pytest.mark.parametrize("script, args", [("plus.sh", ["0", "synth-seq2", "plus nonsense"]),
                                          ("plus_validation.sh", ["0", "lifelongpr nonsense"]),
                                          ("plus_validation.sh", ["0", "lifelongpr plus-b32+nonsense"])])
def test_an_unknown_plus_row_stops_the_batch_before_any_run(tmp_path, script, args):
    done, calls = _batch(tmp_path, script, [str(tmp_path / "out"), *args])
    assert done.returncode == 2 and "unknown row nonsense" in done.stderr
    assert not [c for c in calls if c.startswith("run ")]


def test_a_row_of_parts_joined_by_plus_takes_every_parts_overrides(tmp_path):
    row = "plus-b32+plus-infonce-0.3+plus-blr-0.001"
    done, calls = _batch(tmp_path, "plus_validation.sh", [str(tmp_path / "val"), "0", f"lifelongpr {row}"])
    assert done.returncode == 0, done.stderr
    combined = next(c for c in calls if c.startswith("run ") and f"{row}-seed0" in c)
    assert "--method lifelongpr-plus " in combined
    for override in ("method.later_batch_size=32", "method.infonce_weight=0.3", "method.backbone_lr=0.001",
                     f"name={row}"):
        assert f"--set {override}" in combined
    # the faithful row is no part: a combination of it would not be the variant
    done, calls = _batch(tmp_path, "plus_validation.sh", [str(tmp_path / "val2"), "0", "lifelongpr lifelongpr+plus-b32"])
    assert done.returncode == 2 and "combines the faithful row" in done.stderr
    assert not [c for c in calls if c.startswith("run ") and "val2" in c]


def test_the_validation_rows_run_on_the_split_as_the_test_batch_runs_them(tmp_path):
    # a row is the same run in both batches (method and overrides): only the data differ
    runs = {}
    for where, script, args in (("val", "plus_validation.sh", ["0", "lifelongpr plus-pool"]),
                                ("test", "plus.sh", ["0", "synth-seq2", "lifelongpr plus-pool"])):
        (tmp_path / where).mkdir()
        done, calls = _batch(tmp_path / where, script, [str(tmp_path / where / "out"), *args])
        assert done.returncode == 0, done.stderr
        runs[where] = [c.split(" args=", 1)[1].split() for c in calls if c.startswith("run ")]
    assert len(runs["val"]) == len(runs["test"]) == 2

    def without_paths(words: list[str]) -> list[str]:
        kept, skip = [], False
        for word in words:
            if not skip and word not in ("--protocol", "--out") and not word.startswith("base_model="):
                kept.append(word)
            skip = word in ("--protocol", "--out")
        return kept

    for val, test in zip(runs["val"], runs["test"]):
        assert val[val.index("--protocol") + 1] == "data/synth-seq2-val/protocol.yaml"
        assert test[test.index("--protocol") + 1] == "data/synth-seq2/protocol.yaml"
        assert without_paths(val) == without_paths(test)
    # the pool row loads the faithful row's first stage in both
    assert "method.prompt_pool=true" in runs["val"][1]
    assert any(w.startswith("base_model=") and "lifelongpr-seed0" in w for w in runs["val"][1])


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_stopping_the_batch_stops_its_runs(tmp_path, jobs):
    import signal
    import time

    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "lifelongpr").write_text(FAKE_LIFELONGPR)
    (fake / "lifelongpr").chmod(0o755)
    out = tmp_path / "tau"
    held = out / "tau-0.5-seed0"
    inherited = {k: v for k, v in os.environ.items() if k not in ("JOBS", "THREADS")}
    # the run waits for a file that never comes (up to a minute): only a signal ends it sooner
    batch = subprocess.Popen(["bash", str(SCRIPT.parent / "tau_sweep.sh"), str(out), "0"], cwd=tmp_path,
                             env={**inherited, "PATH": f"{fake}{os.pathsep}{os.environ['PATH']}",
                                  "FAKE_DIR": str(fake), "JOBS": jobs, "RUN_HOLD": str(held),
                                  "RUN_AWAIT": str(tmp_path / "never")},
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        for _ in range(600):
            if (held / "started").exists():
                break
            time.sleep(0.1)
        assert (held / "started").exists()
        pid = int((held / "pid").read_text())
        batch.send_signal(signal.SIGTERM)
        assert batch.wait(timeout=30) == 143
        try:
            os.kill(pid, 0)
            alive = True
        except ProcessLookupError:
            alive = False
        assert not alive  # the run was stopped with the batch, not left behind
    finally:
        if batch.poll() is None:
            batch.kill()


def test_base_candidates_are_looked_for_only_for_runs_that_start_and_load_one(tmp_path):
    # other_bases loads each candidate file with torch (seconds each): a batch passing finished or
    # resumed runs, or runs that train their own first stage (FT), must not pay for it
    out = tmp_path / "h2h"
    for seed in (0, 1):
        base = out / "synth-seq2" / f"ft-seed{seed}" / "stage_0.pt"
        base.parent.mkdir(parents=True)
        base.write_bytes(b"x")
    started = out / "synth-seq1" / "incloud-seed0"
    started.mkdir(parents=True)
    (started / "config.json").write_text(json.dumps({"config": {"base_model": None}}))
    bindir = tmp_path / "bin"
    bindir.mkdir()
    loads = tmp_path / "loads.log"
    # logs the file each torch check is asked about, then runs it for real
    (bindir / "python").write_text(
        f'#!/bin/sh\ncase "$2" in *torch.load*) echo "$3" >> "{loads}" ;; esac\nexec "{sys.executable}" "$@"\n')
    (bindir / "python").chmod(0o755)
    done, calls = _batch(tmp_path, "head_to_head.sh", [str(out), "0 1", "synth-seq1", "ft incloud"],
                         PATH=f"{bindir}{os.pathsep}{tmp_path / 'fake'}{os.pathsep}{os.environ['PATH']}")
    assert done.returncode == 0, done.stderr
    assert len([c for c in calls if c.startswith("run ")]) == 4
    # only the new InCloud run (seed 1) looked at the other sequence's base of its seed
    assert loads.read_text().split() == [str(out / "synth-seq2" / "ft-seed1" / "stage_0.pt")]


def test_every_ablation_row_of_a_seed_takes_the_first_stage_row_a_recorded(tmp_path):
    # row (a) loaded a base from elsewhere, and the head-to-head's folder has since got a base of
    # the same seed (trained on another machine: another model): the later rows still follow row (a)
    out, h2h = tmp_path / "abl", tmp_path / "h2h"
    first = out / "a-random-random-seed0"
    first.mkdir(parents=True)
    recorded = tmp_path / "elsewhere" / "stage_0.pt"
    recorded.parent.mkdir()
    recorded.write_bytes(b"x")
    (first / "config.json").write_text(json.dumps({"config": {"base_model": str(recorded)}}))
    newer = h2h / "synth-seq2" / "ft-seed0" / "stage_0.pt"
    newer.parent.mkdir(parents=True)
    newer.write_bytes(b"x")
    done, calls = _batch(tmp_path, "ablations.sh", [str(out), "0"], H2H=str(h2h))
    assert done.returncode == 0, done.stderr
    runs = [c for c in calls if c.startswith("run ")]
    assert len(runs) == 9
    assert all(f"--set base_model={recorded}" in c for c in runs), runs
    # with that file gone, the later rows load row (a)'s own stage_0.pt (the same model), still
    # not the head-to-head's
    recorded.unlink()
    for row in out.iterdir():
        if row != first and row.is_dir():
            for f in row.iterdir():
                f.unlink()
            row.rmdir()
    (tmp_path / "fake" / "calls.log").unlink()
    done, calls = _batch(tmp_path, "ablations.sh", [str(out), "0"], H2H=str(h2h))
    assert done.returncode == 0, done.stderr
    later = [c for c in calls if c.startswith("run ") and c.split()[1] != str(first)]
    assert len(later) == 8
    assert all(f"--set base_model={first / 'stage_0.pt'}" in c for c in later), later


def test_later_rows_fall_back_to_a_sibling_rows_base_when_the_first_rows_is_gone(tmp_path):
    # a new disk: row (a) finished elsewhere (its config.json names a base this machine lacks, and
    # it kept no stage_0.pt); row (f) has since trained the seed's first stage here
    out = tmp_path / "abl"
    first, trained, run = (out / f"{row}-seed1" for row in ("a-random-random", "f-full", "strategy-one-stage"))
    first.mkdir(parents=True)
    (first / "config.json").write_text(json.dumps({"config": {"base_model": str(tmp_path / "gone" / "stage_0.pt")}}))
    for other in ("b-random-greedy-seed1", "f-full-seed10", "f-full-seed2"):  # no base, other seeds
        (out / other).mkdir()
    (out / "f-full-seed10" / "stage_0.pt").write_bytes(b"x")
    (out / "f-full-seed2" / "stage_0.pt").write_bytes(b"x")

    def candidates(row_run: Path) -> list[str]:
        return subprocess.run(
            ["bash", "-c", f'. "{SCRIPT}"; row_bases "$@"', "bash", str(first), str(row_run), str(tmp_path / "h2h"),
             "synth-seq2", "1"],
            check=True, capture_output=True, text=True, env=_python_env(tmp_path)).stdout.split()

    assert _shared(run, *map(Path, candidates(run))) == []  # nothing of seed 1 yet: it trains its own
    trained.mkdir()
    (trained / "stage_0.pt").write_bytes(b"x")
    assert _shared(run, *map(Path, candidates(run))) == ["--set", f"base_model={trained / 'stage_0.pt'}"]
    # a row never offers itself, and row (a)'s own file, where it exists, comes before any sibling's
    assert str(trained / "stage_0.pt") not in candidates(trained)
    (first / "stage_0.pt").write_bytes(b"x")
    assert _shared(run, *map(Path, candidates(run))) == ["--set", f"base_model={first / 'stage_0.pt'}"]


def test_plus_runs_the_faithful_method_from_its_rows_base_and_reports_it_with_the_baselines(tmp_path):
    out, h2h = tmp_path / "plus", tmp_path / "h2h"
    for method in ("ft", "incloud", "lifelongpr"):  # the head-to-head's finished runs of seed 0
        (h2h / "synth-seq2" / f"{method}-seed0").mkdir(parents=True)
    done, calls = _batch(tmp_path, "plus.sh", [str(out), "0", "synth-seq2", "lifelongpr plus"], H2H=str(h2h))
    assert done.returncode == 0, done.stderr
    runs = {c.split()[1]: c for c in calls if c.startswith("run ")}
    faithful, plus = runs[str(out / "synth-seq2" / "lifelongpr-seed0")], runs[str(out / "synth-seq2" / "plus-seed0")]
    assert "--method lifelongpr " in faithful and "--method lifelongpr-plus " in plus
    # the head-to-head has no stage_0.pt here: the faithful row trains the base, the plus row loads it
    assert "base_model" not in faithful
    assert f"--set base_model={out / 'synth-seq2' / 'lifelongpr-seed0' / 'stage_0.pt'}" in plus
    report = (tmp_path / "fake" / "report.args").read_text().split()
    assert str(out / "synth-seq2") in report
    assert str(h2h / "synth-seq2" / "ft-seed0") in report and str(h2h / "synth-seq2" / "incloud-seed0") in report
    # not the head-to-head's faithful runs: this batch has its own, of the same label and seeds
    assert str(h2h / "synth-seq2" / "lifelongpr-seed0") not in report


def _plan_of_later_stage(sets, capsys):
    from lifelongpr.cli import main

    args = ["plan", "--protocol", "synth-seq2", "--method", "lifelongpr-plus", "--config", "small"]
    for item in sets:
        args += ["--set", item]
    assert main(args) == 0
    return json.loads(capsys.readouterr().out)["stages"][1]["phases"]


def test_the_one_stage_row_trains_the_two_phases_epochs_in_one(capsys):
    # the faithful two-stage's 40 + 40 epochs as one phase: the same epochs x samples
    one_stage = _plan_of_later_stage(_row_settings("plus-one-stage"), capsys)
    two_stage = _plan_of_later_stage([], capsys)
    assert [phase["trainable"] for phase in one_stage] == ["all"]
    assert one_stage[0]["epochs"] == sum(phase["epochs"] for phase in two_stage) == 12


def _plus_row(row: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "-c", f'. "{SCRIPT.with_name("plus_rows.sh")}"; plus_row_settings "{row}"'],
                          capture_output=True, text=True)


def _row_settings(row: str) -> list[str]:
    done = _plus_row(row)
    assert done.returncode == 0, done.stderr
    return done.stdout.split()


def test_the_screens_rows_mean_the_same_runs_whatever_the_variant_ships():
    from lifelongpr.config import build_run_config

    # the two methods' own rows run them as they ship
    assert _row_settings("lifelongpr") == _row_settings("lifelongpr-plus") == []

    def method_of(row):
        cfg = build_run_config("synth-seq2", "lifelongpr-plus", overrides=_row_settings(row), config="small")
        return cfg.method

    # `plus` is the screen's base, int8 replay with every other setting the faithful method's,
    # pinned against the shipped defaults the screen chose
    base = method_of("plus")
    assert (base["replay_storage"], base["later_batch_size"], base["infonce_weight"]) == ("int8", 0, 0.0)
    # a part goes on top of the base, and a combination takes every part's
    combined = method_of("plus-float32+plus-b32+plus-infonce-0.3")
    assert (combined["replay_storage"], combined["later_batch_size"], combined["infonce_weight"]) == \
        ("float32", 32, 0.3)
    for row in ("lifelongpr-plus+plus-b32", "plus-b32+lifelongpr"):
        done = _plus_row(row)
        assert done.returncode == 2 and "combines" in done.stderr


def test_plus_runs_the_two_methods_as_they_ship_by_default(tmp_path):
    out = tmp_path / "plus"
    done, calls = _batch(tmp_path, "plus.sh", [str(out), "0", "synth-seq2"])
    assert done.returncode == 0, done.stderr
    runs = {c.split()[1]: c for c in calls if c.startswith("run ")}
    assert set(runs) == {str(out / "synth-seq2" / f"{row}-seed0") for row in ("lifelongpr", "lifelongpr-plus")}
    shipped = runs[str(out / "synth-seq2" / "lifelongpr-plus-seed0")]
    assert "--method lifelongpr-plus " in shipped and "--set name=lifelongpr-plus" in shipped
    assert "method." not in shipped  # no row setting on top of the shipped ones
