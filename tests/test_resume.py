"""Checkpoint and resume (launch/checkpoint.py): an interrupted in-process run, resumed with the same command
plus --resume, gives the trials of one uninterrupted run bit for bit (every trials.csv column but wall_s);
corrupt checkpoints and contradicting commands are refused with errors that name them."""

import csv
import io
import json
import os
import signal
import subprocess
import time
from contextlib import redirect_stderr
from dataclasses import astuple
from pathlib import Path

import numpy as np
import pytest
from helpers import PY, falconet

from agent_node.learner import TDFalconLearner
from launch.checkpoint import CheckpointError, Checkpointing
from launch.config import RunConfig
from launch.inprocess import run_inprocess
from policy_store.params import FieldParams

CLI = falconet("run")


def _columns(path: Path) -> tuple[list[list[str]], list[float]]:
    """trials.csv as (its rows without wall_s, exactly as written; the wall_s column)."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0][-1] == "wall_s"
    return [r[:-1] for r in rows], [float(r[-1]) for r in rows[1:]]


# Runs `exec` of its arguments with SIGINT ignored, as a shell starts a background job: the launcher must take
# SIGINT itself rather than rely on the interpreter's default KeyboardInterrupt handler.
_SIGINT_IGNORED = (
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); os.execv(sys.argv[1], sys.argv[1:])"
)


def _interrupt_when(command: list[str], ready, what: str, timeout: float = 60.0) -> tuple[int, str]:
    """Start `command` in a process group of its own, with SIGINT inherited as ignored (a background job), and,
    once ready() holds (polled, bounded; fails at once if the run ends first), send the group SIGINT as a
    terminal's Ctrl-C does; (exit status, stderr)."""
    proc = subprocess.Popen(
        [PY, "-c", _SIGINT_IGNORED, *command], stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            assert proc.poll() is None, f"the run ended before {what}: {proc.stderr.read()}"
            assert time.monotonic() < deadline, f"not {what} within {timeout} s"
            time.sleep(0.005)
        os.killpg(proc.pid, signal.SIGINT)
        err = proc.communicate(timeout=60)[1]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    return proc.returncode, err


@pytest.mark.parametrize(
    "domain,trials,seeds,workers",
    [
        ("herding", 80, 1, 1),  # three shepherds on one shared field
        ("minefield", 4000, 2, 2),  # two seeds in two worker processes: Ctrl-C reaches both (4,000 trials: a
        # seed takes seconds, so neither can finish before the other has checkpointed)
    ],
)
@pytest.mark.slow
@pytest.mark.integration
def test_interrupted_run_resumes_to_the_same_trials(tmp_path, domain, trials, seeds, workers):
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) once every seed has checkpointed; the same
    command with --resume finishes the run; trials.csv equals an uninterrupted run's but for wall_s."""
    command = [
        *CLI,
        domain,
        "--mode",
        "inprocess",
        "--trials",
        str(trials),
        "--seeds",
        str(seeds),
        "--workers",
        str(workers),
        "--checkpoint-every",
        "10",
    ]
    part = tmp_path / "part"
    checkpoints = [part / "checkpoint" / f"seed{s}" / "state.ckpt" for s in range(seeds)]
    status, err = _interrupt_when(
        [*command, "--out", str(part)], lambda: all(p.exists() for p in checkpoints), "every seed's first checkpoint"
    )
    assert status == 130, err
    stopped = [
        int(line.split("stopped after trial ")[1].split(";")[0])
        for line in err.splitlines()
        if "stopped after trial" in line
    ]
    assert len(stopped) == seeds and all(t < trials for t in stopped), err
    assert not (part / "trials.csv").exists()

    resumed = subprocess.run(
        [*command, "--out", str(part), "--resume", str(part)], capture_output=True, text=True, timeout=120
    )
    assert resumed.returncode == 0, resumed.stderr
    assert resumed.stderr.count("resuming after trial") == seeds
    full = tmp_path / "full"
    proc = subprocess.run([*command, "--out", str(full)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr

    (ours, wall), (theirs, _) = _columns(part / "trials.csv"), _columns(full / "trials.csv")
    assert len(ours) == 1 + trials * seeds
    assert ours == theirs
    # wall_s continues from the checkpoint: per seed it never goes back across the interruption
    for s in range(seeds):
        per_seed = wall[s * trials : (s + 1) * trials]
        assert all(b >= a for a, b in zip(per_seed, per_seed[1:])), s


def _run(config: RunConfig, checkpointing: Checkpointing | None = None) -> list:
    with redirect_stderr(io.StringIO()):
        return run_inprocess(config, checkpointing)


def _trials(results) -> list[tuple]:
    return [astuple(r)[:-1] for res in results for r in res.rows]


@pytest.mark.slow
def test_resume_with_more_trials_and_leftover_rows(tmp_path):
    """A run of 150 trials resumed to 400 equals one 400-trial run (minus wall_s), even when rows.csv holds
    rows past the checkpoint (a crash between appending rows and writing state.ckpt); traffic, 4 vehicles on
    a shared field, whose fields need exact cached sums to resume bit for bit."""
    out = tmp_path / "run"
    _run(RunConfig("traffic", trials=150, out=str(out)), Checkpointing(50))
    with open(out / "checkpoint" / "seed0" / "rows.csv", "a") as fh:
        fh.write("0,151,0.5,40,999,0.1,9.9\n0,152,0.5,4")  # and a torn last line
    resumed = _run(RunConfig("traffic", trials=300, out=str(out)), Checkpointing(50, resume=True))
    whole = _run(RunConfig("traffic", trials=300, out=str(tmp_path / "whole")))
    assert _trials(resumed) == _trials(whole)
    assert resumed[0].field_nodes == whole[0].field_nodes
    assert (resumed[0].env_steps, resumed[0].decisions) == (whole[0].env_steps, whole[0].decisions)
    with open(out / "checkpoint" / "seed0" / "rows.csv", newline="") as fh:
        assert len(list(csv.reader(fh))) == 1 + 300  # the leftover rows are gone


def _damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "flip":
        i = len(data) // 2
        path.write_bytes(data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1 :])
    else:
        path.write_bytes(data[: len(data) // 2])


@pytest.mark.parametrize(
    "file,how,message",
    [
        ("state.ckpt", "flip", "checksum mismatch, the file is corrupt or truncated"),
        ("state.ckpt", "truncate", "is corrupt or truncated"),
        ("rows.csv", "truncate", "the file is truncated"),
    ],
)
def test_corrupt_checkpoint_is_refused_naming_the_file(tmp_path, file, how, message):
    out = tmp_path / "run"
    config = RunConfig("minefield", trials=60, out=str(out))
    _run(config, Checkpointing(20))
    path = out / "checkpoint" / "seed0" / file
    _damage(path, how)
    with pytest.raises(CheckpointError, match=message) as err:
        _run(config, Checkpointing(20, resume=True))
    assert str(path) in str(err.value)


@pytest.mark.slow
@pytest.mark.integration
def test_cli_reports_a_corrupt_checkpoint(tmp_path):
    out = tmp_path / "run"
    command = [*CLI, "minefield", "--mode", "inprocess", "--trials", "30", "--out", str(out)]
    assert subprocess.run(command, capture_output=True, timeout=60).returncode == 0
    state = out / "checkpoint" / "seed0" / "state.ckpt"
    _damage(state, "flip")
    proc = subprocess.run([*command, "--resume", str(out)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert f"falconet: error: checkpoint {state}: checksum mismatch" in proc.stderr


HERDING = [*CLI, "herding", "--mode", "inprocess", "--trials", "20"]


@pytest.fixture(scope="module")
def herding_run(tmp_path_factory) -> Path:
    """A finished 20-trial herding run (refused resumes leave it as it is, so the tests share it)."""
    out = tmp_path_factory.mktemp("herding") / "run"
    proc = subprocess.run([*HERDING, "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.mark.parametrize(
    "args,message",
    [
        (["--sharing", "individual"], "--sharing is 'individual' here, 'shared' in the run"),
        (["--param", "eta=0.3"], f"--param eta is 0.3 here, {RunConfig('herding').params.eta} in the run"),
        (["--team", "cat"], "--sensing is 'cat' here, 'nam' in the run"),
        (["--seeds", "2"], "--seeds is 2 here, 1 in the run"),
        (["--trials", "10"], "seed 0 has already played 20 trials, more than --trials 10"),
        (["--mode", "distributed"], "--mode is 'distributed' here, 'inprocess' in the run"),
        (["--out", "elsewhere"], "contradicts it"),
    ],
)
@pytest.mark.slow
@pytest.mark.integration
def test_cli_refuses_a_contradicting_resume(herding_run, args, message):
    out = herding_run
    before = (out / "trials.csv").read_bytes(), (out / "run.json").read_bytes()
    proc = subprocess.run([*HERDING, *args, "--resume", str(out)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert ((out / "trials.csv").read_bytes(), (out / "run.json").read_bytes()) == before


def _rows(path: Path) -> list[dict]:
    """The complete lines of a world's rows file (JSON lines)."""
    data = path.read_bytes()
    return [json.loads(line) for line in data[: data.rfind(b"\n") + 1].decode().splitlines() if line.strip()]


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("policy", ["replica", "central"])
def test_interrupted_distributed_run_resumes(tmp_path, policy):
    """Ctrl-C to a distributed minefield run once its world has written 40 rows; the same command with
    --resume finishes it: the rows before the interruption are kept as they were, trials.csv has trials
    1..N once each, the store comes back with the field of its shutdown snapshot (nodes never go back), and
    every process of the resumed run exits 0. The trials after the resume point are not compared with an
    uninterrupted run: a rejoining agent recomputes its epsilon and reseeds its RNG (agent_node.node); its
    replica starts from a snapshot of the store's loaded field."""
    trials, out = 400, tmp_path / "run"
    command = [*CLI, "minefield", "--mode", "distributed", "--trials", str(trials), "--run", "rs", "--out", str(out)]
    command += ["--policy", policy]
    logs, snapshots = out / "logs" / "rs-s0", out / "snapshots" / "rs-s0"
    status, err = _interrupt_when(
        command,
        lambda: (logs / "rows.jsonl").exists() and len(_rows(logs / "rows.jsonl")) >= 40,
        "40 trial rows",
        timeout=30.0,
    )
    assert status == 130, err
    before = _rows(logs / "rows.jsonl")
    assert 40 <= len(before) < trials, "interrupted too late to test a resume"
    assert not list(logs.glob("*.pid")), "a child outlived the interrupted launcher"
    assert not list(snapshots.glob("store.*.wal")), "no shutdown snapshot: the store's write-ahead log is left"
    assert json.loads((out / "run.json").read_text())["run"] == "rs"

    resumed = subprocess.run([*command, "--resume", str(out)], capture_output=True, text=True, timeout=60)
    assert resumed.returncode == 0, resumed.stderr  # RunFailed (exit 1) unless every child exited 0
    after = _rows(logs / "rows.jsonl")
    assert after[: len(before)] == before
    assert [r["trial"] for r in after] == list(range(1, trials + 1))
    with open(out / "trials.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert [(int(r["seed"]), int(r["trial"])) for r in table] == [(0, t) for t in range(1, trials + 1)]
    assert [int(r["steps"]) for r in table[: len(before)]] == [r["steps"] for r in before]
    assert int(table[len(before)]["nodes"]) >= before[-1]["nodes"]
    store_log = (logs / "store.log").read_text()
    assert "resumed run: start of store" in store_log
    loaded = int(store_log.rsplit("field 'shared' loaded from ", 1)[1].split(": ")[1].split(" nodes")[0])
    assert loaded >= before[-1]["nodes"]
    worlds = json.loads((out / "distributed.json").read_text())["worlds"]
    assert worlds[0]["resumed_after_trial"] == len(before) and worlds[0]["trials"] == trials
    if policy == "replica":  # both launches' agent processes reported, the resumed one from the loaded field
        assert worlds[0]["replica"]["vehicle"]["processes"] == 2
        agent_log = (logs / "agent-vehicle.log").read_text()
        assert agent_log.count("follows store incarnation") == 2


def test_resume_needs_a_run_directory(tmp_path):
    with pytest.raises(CheckpointError, match="no .*run.json; the directory holds no in-process run"):
        _run(RunConfig("minefield", trials=5, out=str(tmp_path)), Checkpointing(5, resume=True))


def test_a_fresh_run_replaces_an_earlier_runs_checkpoints(tmp_path):
    """Without --resume the run starts from trial 1, and a later --resume continues the new run, not the old."""
    out = str(tmp_path / "run")
    _run(RunConfig("minefield", trials=40, seeds=2, out=out), Checkpointing(10))
    _run(RunConfig("minefield", trials=30, seeds=1, out=out), Checkpointing(10))
    assert not (tmp_path / "run" / "checkpoint" / "seed1").exists()
    resumed = _run(RunConfig("minefield", trials=50, seeds=1, out=out), Checkpointing(10, resume=True))
    assert _trials(resumed) == _trials(_run(RunConfig("minefield", trials=50, out=str(tmp_path / "w"))))


def test_learner_state_round_trip():
    """load_state continues epsilon and the RNG stream exactly; state() is refused mid-trial; bad states are
    ValueErrors naming the entry."""
    params = FieldParams(epsilon_start=0.6, epsilon_decay=0.01)

    class Flat:
        def predict(self, state):
            return np.full(5, 0.5)

        def learn(self, state, action, q):
            return 0

    def play(learner, n):
        actions = []
        for _ in range(n):
            actions.append(learner.start(np.zeros(2)))
            actions += [learner.step(0.0, np.zeros(2)) for _ in range(3)]
            learner.finish(0.0)
        return actions

    a = TDFalconLearner(Flat(), 5, params, np.random.default_rng(1))
    play(a, 10)
    b = TDFalconLearner(Flat(), 5, params, np.random.default_rng(99))
    b.load_state(a.state())
    assert b.epsilon == a.epsilon == pytest.approx(0.5)
    assert play(a, 20) == play(b, 20) and a.epsilon == b.epsilon
    a.start(np.zeros(2))
    with pytest.raises(RuntimeError, match="between trials"):
        a.state()
    for bad, message in (
        ({"rng": b.state()["rng"]}, "needs 'epsilon'"),
        ({"epsilon": 1.5, "rng": b.state()["rng"]}, "epsilon must lie in"),
        ({"epsilon": 0.1, "rng": {"bit_generator": "MT19937"}}, "not a PCG64 state"),
    ):
        with pytest.raises(ValueError, match=message):
            b.load_state(bad)


def test_checkpoint_interval_must_be_positive():
    for bad in (0, -5, True, 2.5):
        with pytest.raises(ValueError, match="--checkpoint-every must be a positive integer"):
            Checkpointing(bad)
