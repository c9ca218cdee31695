"""Faults on purpose: SIGKILL of real ``jaxsusp search`` and ``jaxsusp tune`` processes (at a
random moment after the first checkpoint, and frozen in the middle of a file write), then
``--resume``; the lock of a run directory; options refused with ``--resume``.

The killed processes are the console script itself (``python -m jaxsusp.cli``) on the short
scenario set (0.5 s horizons), population 4 and three generations, or four tuning steps on a
0.2 s road, so that each run takes seconds.  "Equal" is checked against an uninterrupted run
of the same command: every record and the NSGA-II state (solve times aside), the front, the
validation and best files; for tune, the history, the gains and the JSON result (timings aside).
"""

from __future__ import annotations

import csv
import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from jaxsusp.cli import main
from jaxsusp.io import LOCK_NAME, TEMP_SUFFIX, run_lock

SCENARIOS = str(Path(__file__).parent / "data" / "short_scenarios.json")
# Seed 0: a run that ranks designs (and writes best.json) with the default JAX backend.
SEARCH = ["search", "--generations", "3", "--population", "4", "--seed", "0", "--scenarios", SCENARIOS,
          "--validation", SCENARIOS, "--workers", "1", "--json"]
TUNE = ["tune", "--from", "paper24", "--eps", "0.516", "--rho", "3.98e-5", "--steps", "4", "--roads", "paper",
        "--duration", "0.2", "--objective", "rms", "--validation", SCENARIOS, "--no-progress", "--json"]
#: Result keys that measure time, not the answer.
TIMINGS = {"solve_time", "seconds", "grad_time_s", "step_time_s", "wall_s", "out"}


def _start(argv) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "jaxsusp.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen, timeout: float = 300) -> tuple[dict, str]:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-2000:]
    return json.loads(out.strip().splitlines()[-1]), err


def _wait_for(pred, proc, timeout=240.0, what="condition"):
    t_end = time.monotonic() + timeout
    while not pred():
        assert proc.poll() is None, f"the run ended (rc {proc.returncode}) before {what}"
        assert time.monotonic() < t_end, f"no {what} after {timeout} s"
        time.sleep(0.005)


def _parts(d: Path) -> list[str]:
    try:
        return [n for n in os.listdir(d) if n.endswith(TEMP_SUFFIX)]
    except FileNotFoundError:
        return []


def _stopped(pid: int) -> bool:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] in ("T", "t")


def _descendants(pid: int) -> list[int]:
    """PIDs of every process below ``pid`` (its solver pool: forkserver, workers, tracker)."""
    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    parent[int(d)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    out, todo = [], [pid]
    while todo:
        top = todo.pop()
        kids = [c for c, pp in parent.items() if pp == top]
        out += kids
        todo += kids
    return out


def _sigkill(proc) -> None:
    """SIGKILL ``proc``, then the pool processes it started: a killed search leaves its
    forkserver, resource tracker and a worker behind, orphaned (seen alive 15 min later)."""
    below = _descendants(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    for pid in below:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def _kill_after(proc, delay: float) -> None:
    """SIGKILL ``proc`` ``delay`` seconds from now (it must still be running then)."""
    time.sleep(delay)
    assert proc.poll() is None, "the run finished before the kill"
    _sigkill(proc)


def _kill_mid_write(proc, d: Path, timeout=240.0) -> str:
    """Freeze ``proc`` (SIGSTOP) while one of its writes into ``d`` is in flight — its
    temporary file exists after the stop took effect — and SIGKILL it there.  Returns the
    temporary file's name."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end and proc.poll() is None:
        if _parts(d):
            os.kill(proc.pid, signal.SIGSTOP)
            while not _stopped(proc.pid):
                time.sleep(0.0005)
            caught = _parts(d)
            if caught:
                _sigkill(proc)
                return caught[0]
            os.kill(proc.pid, signal.SIGCONT)  # the rename won the race: wait for the next write
        time.sleep(0.0002)
    pytest.fail("no write caught in flight")


def _assert_nothing_half_written(d: Path) -> int:
    """Every result file present parses completely; returns how many were checked."""
    n = 0
    for p in sorted(d.iterdir()):
        if p.name.startswith("."):
            continue
        if p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".csv":
            rows = list(csv.reader(p.open()))
            assert rows and all(len(r) == len(rows[0]) for r in rows), p.name
        elif p.suffix == ".png":
            raw = p.read_bytes()
            assert raw.startswith(b"\x89PNG") and raw.endswith(b"IEND\xaeB`\x82"), p.name
        elif p.suffix == ".md":
            assert p.read_text().endswith("\n"), p.name
        n += 1
    return n


def _csv_without(path: Path, drop: set) -> list[list[str]]:
    rows = list(csv.reader(path.open()))
    keep = [i for i, h in enumerate(rows[0]) if h not in drop]
    return [[r[i] for i in keep] for r in rows]


def _drop(v, keys=TIMINGS):
    if isinstance(v, dict):
        return {k: _drop(x, keys) for k, x in v.items() if k not in keys}
    if isinstance(v, list):
        return [_drop(x, keys) for x in v]
    return v


@pytest.fixture(scope="module")
def search_ref(tmp_path_factory):
    """An uninterrupted search: (its directory, its JSON result)."""
    d = tmp_path_factory.mktemp("search_ref") / "run"
    res, _ = _finish(_start([*SEARCH, "--out", str(d)]))
    return d, res


def test_search_killed_twice_resumes_to_the_uninterrupted_run(search_ref, tmp_path):
    ref, ref_res = search_ref
    d = tmp_path / "run"
    rng = random.Random(12)
    # Kill 1: at a random moment after the first generation's checkpoint.
    p = _start([*SEARCH, "--out", str(d)])
    _wait_for(lambda: (d / "checkpoint.json").exists(), p, what="a first checkpoint")
    _kill_after(p, rng.uniform(0.0, 1.0))
    assert p.returncode == -signal.SIGKILL
    assert _assert_nothing_half_written(d) >= 2 and (d / LOCK_NAME).exists()
    # Kill 2: the resumed run, frozen and killed in the middle of one of its writes.
    p = _start(["search", "--resume", str(d), "--workers", "1", "--json"])
    part = _kill_mid_write(p, d)
    assert (d / part).exists()  # the write was in flight ...
    _assert_nothing_half_written(d)  # ... and the file it replaces is whole
    gen = json.loads((d / "checkpoint.json").read_text())["generation"]
    res, err = _finish(_start(["search", "--resume", str(d), "--json"]))
    assert "took over the lock" in err and not _parts(d) and not (d / LOCK_NAME).exists()
    assert f"| {4 * gen}/12 [" in err  # it continued from the checkpoint (its bar starts there)
    assert _drop(res) == _drop(ref_res)
    assert _csv_without(d / "designs.csv", {"solve_time"}) == _csv_without(ref / "designs.csv", {"solve_time"})
    ck, ck_ref = (json.loads((x / "checkpoint.json").read_text()) for x in (d, ref))
    assert _drop(ck) == _drop(ck_ref) and ck["generation"] == 3
    for name in ("validation.json", "best.json", "validation.md"):
        assert (d / name).read_bytes() == (ref / name).read_bytes(), name


def test_tune_killed_twice_resumes_to_the_uninterrupted_run(tmp_path):
    ref = tmp_path / "ref"
    ref_res, _ = _finish(_start([*TUNE, "--out", str(ref)]))
    d = tmp_path / "run"
    ck = d / "tune_checkpoint.json"

    def step_done():
        try:
            return (json.loads(ck.read_text()).get("loop") or {}).get("step", 0) >= 1
        except (OSError, ValueError):
            return False

    p = _start([*TUNE, "--out", str(d)])
    _wait_for(step_done, p, what="a checkpointed step")
    _kill_after(p, random.Random(5).uniform(0.0, 0.3))
    assert p.returncode == -signal.SIGKILL and _assert_nothing_half_written(d) >= 1
    p = _start(["tune", "--resume", str(d), "--json"])
    part = _kill_mid_write(p, d)
    assert (d / part).exists()
    _assert_nothing_half_written(d)
    step = (json.loads(ck.read_text())["loop"] or {}).get("step", 0)
    res, err = _finish(_start(["tune", "--resume", str(d), "--json"]))
    assert "took over the lock" in err and step >= 1 and f"| {step}/5 [" in err  # continued from there
    assert _drop(res) == _drop(ref_res) and res["certified"]
    for name in ("history.csv", "gains.json", "validation.csv", "validation.md"):
        assert (d / name).read_bytes() == (ref / name).read_bytes(), name
    assert sorted(x.name for x in d.iterdir()) == sorted(x.name for x in ref.iterdir())  # checkpoint gone


_WRITER = textwrap.dedent("""
    import sys
    from jaxsusp.io import write_csv, write_json
    d, v = sys.argv[1], 0
    while True:
        v += 1
        write_json(d + "/r.json", {"v": v, "data": [[v + 0.1 * i for i in range(100)]] * 4000})
        write_csv(d + "/r.csv", ["v"] + [f"c{i}" for i in range(20)], [[v] + list(range(20))] * 40000)
""")


def test_sigkill_in_the_middle_of_writes_leaves_whole_files(tmp_path):
    """Five writers killed while a write is in flight: the files present are always a whole
    earlier version; the next lock holder removes the temporary files left behind."""
    for _ in range(5):
        p = subprocess.Popen([sys.executable, "-c", _WRITER, str(tmp_path)], stderr=subprocess.PIPE)
        _wait_for(lambda: (tmp_path / "r.csv").exists(), p, what="a first version")
        part = _kill_mid_write(p, tmp_path)
        assert (tmp_path / part).exists()
        r = json.loads((tmp_path / "r.json").read_text())
        assert len(r["data"]) == 4000 and r["data"][-1][-1] == pytest.approx(r["v"] + 9.9)
        rows = list(csv.reader((tmp_path / "r.csv").open()))
        assert len(rows) == 40001 and all(len(x) == 21 and x[0] == rows[1][0] for x in rows[1:])
    assert _parts(tmp_path)
    run_lock(tmp_path, note=lambda m: None).release()
    assert not _parts(tmp_path) and {x.name for x in tmp_path.iterdir()} == {"r.json", "r.csv"}


_HOLDER = ("import sys, time; from jaxsusp.io import run_lock; lock = run_lock(sys.argv[1]); "
           "print('held', flush=True); time.sleep(600)")


@pytest.mark.parametrize("argv", [
    ["search", "--generations", "1", "--population", "2", "--scenarios", SCENARIOS, "--validation", "none"],
    ["grid", "--n-eps", "1", "--n-rho", "1", "--scenarios", SCENARIOS],
    ["tune", "--from", "paper24", "--eps", "0.516", "--rho", "3.98e-5", "--steps", "1", "--no-validate"],
])
def test_second_run_into_a_held_out_is_refused_then_a_stale_lock_is_taken_over(tmp_path, capsys, argv):
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = sorted(x.name for x in tmp_path.iterdir())
        assert main([*argv, "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"in use by another run (PID {holder.pid}" in err
        assert sorted(x.name for x in tmp_path.iterdir()) == before  # no work, nothing written
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    notes = []
    with run_lock(tmp_path, note=notes.append):  # the holder is gone: its lock is stale
        assert len(notes) == 1 and f"PID {holder.pid}" in notes[0] and "is gone" in notes[0]
    assert not (tmp_path / LOCK_NAME).exists()


@pytest.mark.parametrize("argv, named", [
    (["search", "--resume", "{d}", "--population", "24", "--seed", "1"], "--population, --seed"),
    (["search", "--resume", "{d}", "--scenarios", "train", "--workers", "2"], "--scenarios"),
    (["search", "--resume", "{d}", "--overwrite", "--synth", "delta=0.1"], "--overwrite, --synth"),
    (["tune", "--resume", "{d}", "--steps", "9", "--lr", "0.01"], "--steps, --lr"),
    (["tune", "--resume", "{d}", "--from", "paper26", "--no-progress"], "--from"),
])
def test_resume_refuses_options_that_change_the_run(tmp_path, capsys, argv, named):
    """Refused by name, even when the value given is the default; one line, exit 2."""
    assert main([a.format(d=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f": {named} would change it" in err


@pytest.mark.parametrize("argv", [
    ["search", "--resume", "{d}", "--workers", "1", "--executor", "local", "--generations", "5", "--json"],
    ["tune", "--resume", "{d}", "--json", "--no-progress", "--out", "{d}"],
])
def test_resume_allows_options_that_do_not_change_the_run(tmp_path, capsys, argv):
    assert main([a.format(d=tmp_path) for a in argv]) == 2  # past the option check: no checkpoint here
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nothing to resume" in err
    assert list(tmp_path.iterdir()) == []


def test_damaged_checkpoint_state_no_bar_one_line_folder_untouched(search_ref, tmp_path, capsys):
    """A search checkpoint whose NSGA-II state is damaged, and a tune checkpoint whose loop
    state is: one line, no progress bar before it, the folder byte-identical."""
    from jaxsusp.tune import TuneConfig, roads_scenarios
    from jaxsusp.tune_checkpoint import config_data, save_tune_checkpoint

    ck = json.loads((search_ref[0] / "checkpoint.json").read_text())
    ck["algorithm"]["pop"][0]["X"] = "oops"
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "checkpoint.json").write_text(json.dumps(ck))
    train = roads_scenarios("paper", 0.2)
    save_tune_checkpoint(tmp_path / "t", {"config": config_data(TuneConfig(0.516, 3.98e-5, steps=3, scenarios=train),
                                                                train),
                                          "start": {"from": "paper24", "K": [[1.0] * 6, [2.0] * 6]},
                                          "validation": None, "loop": {"step": 1, "cur": {}}})
    for cmd, sub, what in (("search", "s", "algorithm state is corrupted"), ("tune", "t", "loop state is corrupted")):
        before = sorted((x.name, x.read_bytes()) for x in (tmp_path / sub).iterdir())
        assert main([cmd, "--resume", str(tmp_path / sub)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and what in err and "it/s" not in err and "%" not in err, err
        assert sorted((x.name, x.read_bytes()) for x in (tmp_path / sub).iterdir()) == before


def test_tune_certifies_the_final_gains_once(tmp_path, capsys, monkeypatch):
    """The command reports tune()'s own final certificate: with --steps 0 there are exactly two
    LMI certifications (the start and the final check), and the γ reported is an independent
    certify's of the written gains."""
    import jaxsusp.synthesis as synthesis
    import jaxsusp.tune as tune_mod
    from jaxsusp.controllers import load_gains

    calls = []
    real = synthesis.certify

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(synthesis, "certify", counting)
    monkeypatch.setattr(tune_mod, "certify", counting)
    assert main([*TUNE[:TUNE.index("--steps")], "--steps", "0", "--roads", "paper", "--duration", "0.2",
                 "--no-validate", "--no-progress", "--json", "--out", str(tmp_path)]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(calls) == 2 and res["certified"]
    K = load_gains(str(tmp_path / "gains.json"))
    assert real(K[0], K[1], 0.516, 3.98e-5).gamma == pytest.approx(res["gamma"], rel=1e-9)


def test_make_controller_reads_a_gains_file_once(tmp_path, monkeypatch):
    from jaxsusp.controllers import gains_json, load_gains, make_controller

    f = tmp_path / "g.json"
    f.write_text(json.dumps(gains_json(load_gains("paper26"), eps=0.9)))
    reads = []
    real = Path.read_text
    monkeypatch.setattr(Path, "read_text", lambda self, *a, **k: reads.append(self) or real(self, *a, **k))
    c = make_controller("fuzzy", str(f))
    assert reads == [f] and float(c.sector) == 0.9
    d = json.loads(real(f))
    np.testing.assert_array_equal(np.asarray(c.K), np.array([d["K1"], d["K2"]]))


def test_tune_resumed_from_each_steps_checkpoint_equals_the_uninterrupted_loop():
    """tune() resumed from the checkpoint of every step (written to JSON and read back) makes
    the same steps, history, gains and γ as the loop that was never stopped."""
    from jaxsusp.controllers import load_gains
    from jaxsusp.tune import TuneConfig, roads_scenarios, tune

    cfg = TuneConfig(0.516, 3.98e-5, steps=3, scenarios=roads_scenarios("paper", 0.2), objective="rms")
    K0, states = load_gains("paper24"), []
    ref = tune(K0, cfg, on_checkpoint=lambda st: states.append(json.dumps(st)))
    assert [json.loads(st)["step"] for st in states] == [1, 2, 3] and ref.certified
    for st in states:
        state, seen = json.loads(st), []
        res = tune(K0, cfg, resume=state, on_step=lambda k, info: seen.append(k))
        assert seen[0] == state["step"]  # continued, not restarted
        assert json.dumps(res.history) == json.dumps(ref.history)
        np.testing.assert_array_equal(res.K, ref.K)
        assert (res.gamma, res.accepted, res.rejected, res.retracted, res.best_loss) == \
            (ref.gamma, ref.accepted, ref.rejected, ref.retracted, ref.best_loss)


def test_resume_mends_a_designs_csv_left_behind_its_checkpoint(search_ref, tmp_path):
    """Killed between the checkpoint's write and designs.csv's, after the last generation:
    the resumed run (no generation left to run) still writes every record."""
    import shutil

    d = tmp_path / "run"
    shutil.copytree(search_ref[0], d)
    rows = (d / "designs.csv").read_text().splitlines(keepends=True)
    (d / "designs.csv").write_text("".join(rows[:-4]))  # the last generation's 4 records lost
    res, _ = _finish(_start(["search", "--resume", str(d), "--json"]))
    assert (d / "designs.csv").read_bytes() == (search_ref[0] / "designs.csv").read_bytes()
    assert res["evaluations"] == 12 and _drop(res) == _drop(search_ref[1])
