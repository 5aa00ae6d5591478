"""Helpers shared by the tests: falconet command lines, child processes with their logs, liveliness and trial-row
waits, /proc look-ups, a zenoh.Query stand-in and the results contract (docs/testing.md)."""

from __future__ import annotations

import csv
import json
import os
import queue
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from launch.results import TRIAL_COLUMNS
from policy_store.params import FieldParams
from wire import Keys, TrialRecord, callback, payload_bytes, wait_for_tokens

PY = sys.executable
SUMMARY_KEYS = (
    "domain",
    "sensing",
    "sharing",
    "mode",
    "trials",
    "seeds",
    "params",
    "final_success",
    "trials_to_80",
    "nodes_total_final",
    "nodes_max_field_final",
    "wall_s",
    "env_steps_per_s",
    "decisions_per_s",
)


def falconet(*args: str) -> list[str]:
    """The command line of `falconet ARGS`, run by this interpreter."""
    return [PY, "-m", "launch", *args]


def run_falconet(*args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    """`falconet ARGS` to its end; its output is captured as text."""
    return subprocess.run(falconet(*args), capture_output=True, text=True, timeout=timeout)


class Child(subprocess.Popen):
    """A child process whose stdout and stderr go to `log_path`; stdin is /dev/null."""

    def __init__(self, argv: list[str], log_path: Path, **kwargs: Any) -> None:
        self.log_path = log_path
        with open(log_path, "wb") as log:
            super().__init__(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, **kwargs)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


def stop(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """SIGKILL `proc` (with its process group when it leads one) if it is still running, and reap it."""
    if proc.poll() is None:
        try:
            if os.getpgid(proc.pid) == proc.pid:
                os.killpg(proc.pid, signal.SIGKILL)
            else:
                proc.kill()
        except ProcessLookupError:
            pass
    proc.wait(timeout)


class Processes:
    """The child processes of one test, each in a session of its own, logging to DIR/NAME.log; whatever still
    runs at cleanup is killed with its process group."""

    def __init__(self, directory: Path, endpoint: str | None = None) -> None:
        self.directory, self.endpoint = directory, endpoint
        self.started: list[Child] = []

    def spawn(self, name: str, argv: list[str], **kwargs: Any) -> Child:
        """Start `argv`; its output goes to DIR/NAME.log."""
        child = Child(argv, self.directory / f"{name}.log", start_new_session=True, **kwargs)
        self.started.append(child)
        return child

    def start(self, name: str, module: str, *args: str, run: str) -> Child:
        """Start the falconet node `python -m MODULE` of run `run`, connected to this set's router endpoint."""
        assert self.endpoint is not None, "these processes have no router endpoint to connect to"
        return self.spawn(name, [PY, "-m", module, "--connect", self.endpoint, "--run", run, *args])

    def cleanup(self) -> None:
        for child in self.started:
            stop(child)


def store_args(agents: str, params: FieldParams | None = None, *extra: str) -> list[str]:
    """The arguments of a policy store serving `agents` (comma-separated) with `params` (default FieldParams)."""
    return ["--agents", agents, "--params", json.dumps((params or FieldParams()).to_dict()), *extra]


def wait_tokens(session: zenoh.Session, keys: list[str], timeout: float = 30.0) -> None:
    """Until every key's liveliness token is seen; fails naming the missing ones after `timeout` seconds."""
    missing = wait_for_tokens(session, keys, timeout)
    assert not missing, f"liveliness tokens missing after {timeout} s: {sorted(missing)}"


class TrialRows:
    """The trial rows a run's world publishes, decoded, in arrival order, from a subscriber on `session`."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.keys = keys
        self.queue: queue.SimpleQueue[TrialRecord] = queue.SimpleQueue()
        self.sub = session.declare_subscriber(
            keys.trials, callback(lambda s: self.queue.put(TrialRecord.decode(payload_bytes(s.payload), keys.trials)))
        )

    def get(self, timeout: float) -> TrialRecord:
        """The next row; queue.Empty after `timeout` seconds without one."""
        return self.queue.get(timeout=timeout)

    def empty(self) -> bool:
        return self.queue.empty()

    def drain(self) -> list[TrialRecord]:
        """The rows that have arrived and were not taken yet."""
        rows = []
        while True:
            try:
                rows.append(self.queue.get_nowait())
            except queue.Empty:
                return rows

    def close(self) -> None:
        self.sub.undeclare()


def alive(pid: int) -> bool:
    """True while `pid` exists and is not a zombie (/proc and kill(pid, 0))."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def children(pid: int) -> list[int]:
    """Pids whose parent is `pid`, from /proc/*/stat."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if int(fields[1]) == pid:
                found.append(int(entry.name))
    return sorted(found)


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def check_results_contract(out: Path, trials: int, seeds: list[int], mode: str) -> dict:
    """OUT holds trials.csv (the columns, every seed's trials), summary.json (every key) and both plots; returns
    the summary."""
    rows = read_csv(out / "trials.csv")
    assert list(rows[0]) == TRIAL_COLUMNS
    assert len(rows) == trials * len(seeds) and sorted({int(r["seed"]) for r in rows}) == seeds
    summary = json.loads((out / "summary.json").read_text())
    for key in SUMMARY_KEYS:
        assert key in summary, key
    assert summary["mode"] == mode and summary["trials"] == trials and summary["seeds"] == seeds
    assert (out / "success.png").stat().st_size > 1000 and (out / "nodes.png").stat().st_size > 1000
    return summary


class FakeQuery:
    """Stands in for a zenoh.Query in PolicyStore.handle: records each reply (kind, payload) and whether the
    query was finalised."""

    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self.payload = key, payload
        self.replies: list[tuple[str, bytes]] = []
        self.finalised = False

    def reply(self, _key: str, payload: bytes) -> None:
        self.replies.append(("ok", payload))

    def reply_err(self, payload: bytes) -> None:
        self.replies.append(("err", payload))

    def __enter__(self) -> FakeQuery:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finalised = True


def field_from_nodes(params: FieldParams, ws: Any, wa: Any, wr: Any, cls: Any = None) -> Any:
    """A field (CognitiveField, or `cls`) holding exactly these templates (one row per node), loaded through a
    snapshot, so that its caches and exact-state index are rebuilt as on load."""
    from policy_store.field import CognitiveField, seal

    ws, wa, wr = (np.asarray(t, float) for t in (ws, wa, wr))
    body = {
        "state_dim": ws.shape[1],
        "n_actions": wa.shape[1],
        "n_nodes": len(ws),
        "params": params.to_dict(),
        "dtype": "<f8",
        "w_state": ws.tobytes(),
        "w_action": wa.tobytes(),
        "w_reward": wr.tobytes(),
    }
    return (cls or CognitiveField).from_bytes(seal("falconet.cognitive_field", 1, body))
