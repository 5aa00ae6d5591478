"""Soak: a long distributed run in which no process's memory grows beyond 20% after warm-up.

A real `falconet run echo` (3 agents, shared field, embedded router) runs as a subprocess. Echo's field
saturates at a few nodes (3 here) within the first trials, so the learning state stops growing: what grows
after warm-up is a leak, or the few records every trial legitimately adds (the world's trial rows and step
latencies, the launcher's bus rows: well under 1 KiB a trial). The launcher (with the router inside it) and
each child found through OUT/logs/<run>/<name>.pid (store, world, three agents) are sampled every EVERY new rows
of OUT/logs/<run>/rows.jsonl: VmRSS from /proc/<pid>/status. The file is polled with a short bounded wait (the
launcher's own exit), never a sleep.

Bounds. The run's rate depends on the machine and its load (several times slower on a loaded machine than
on an idle one), so one trial count cannot give the same duration everywhere: the run is bounded by TRIALS and
the sampling by BUDGET_S (from the first row), whichever ends first; at the budget the test stops the run
with SIGTERM (the launcher's clean stop, exit status 130). Warm-up is the first WARMUP of the run, by time or
by trials, whichever comes first. The test fails cleanly when fewer than MIN_SAMPLES samples follow warm-up.

Asserted, for every process: max RSS after warm-up <= GROWTH x RSS at the end of warm-up; no child was
restarted or exited mid-run; the launcher exits 0 (all trials played) or 130 (stopped at the budget).
The table of the numbers is printed (`pytest -s tests/test_soak.py`). FALCONET_SOAK_S sets the budget (default
35 s) for a longer soak.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from helpers import falconet

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(180)]

RUN = "soak"
AGENTS = ("agent_0", "agent_1", "agent_2")
CHILDREN = ("store", "world", *(f"agent-{a}" for a in AGENTS))
TRIALS = 20_000  # the run's bound: several times what an idle machine plays in BUDGET_S
BUDGET_S = float(os.environ.get("FALCONET_SOAK_S", "35"))  # seconds of sampling from the first row; then SIGTERM
WARMUP = 0.25  # fraction of the run (of BUDGET_S or of TRIALS, whichever is reached first)
EVERY = 10  # trial rows between two samples
MIN_SAMPLES = 20  # samples after warm-up, at least
GROWTH = 1.2  # max RSS after warm-up / RSS at the end of warm-up, at most
FIRST_ROW_S = 60.0  # seconds for the processes to start and the first trial to end
POLL_S = 0.05  # wait between two looks at the rows file


def _rss_kib(pid: int) -> int:
    """VmRSS of `pid` in KiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"/proc/{pid}/status has no VmRSS")


class RowCounter:
    """Counts the complete lines of a growing file, reading only what was appended since the last call."""

    def __init__(self, path: Path) -> None:
        self.path, self.offset, self.count = path, 0, 0

    def __call__(self) -> int:
        if self.path.exists():
            with open(self.path, "rb") as fh:
                fh.seek(self.offset)
                data = fh.read()
            self.offset += len(data)
            self.count += data.count(b"\n")
        return self.count


def _pids(logs: Path) -> dict[str, int]:
    return {name: int((logs / f"{name}.pid").read_text()) for name in CHILDREN}


def test_no_process_memory_grows_after_warm_up(tmp_path):
    out = tmp_path / "out"
    logs = out / "logs" / f"{RUN}-s0"
    err_path = tmp_path / "launcher.err"
    with open(err_path, "wb") as err:
        proc = subprocess.Popen(
            falconet("run", "echo", "--option", "n_agents=3", "--trials", str(TRIALS), "--out", str(out), "--run", RUN),
            stdout=subprocess.DEVNULL,
            stderr=err,
            stdin=subprocess.DEVNULL,
        )
    rows = RowCounter(logs / "rows.jsonl")
    samples: list[tuple[int, float, dict[str, int]]] = []  # (rows, seconds since the first row, KiB per process)
    warm: int | None = None  # index of the sample that ends warm-up
    pids: dict[str, int] = {}
    first_row_by = time.monotonic() + FIRST_ROW_S
    start, stopped, code = 0.0, False, None
    try:
        while True:
            try:
                code = proc.wait(timeout=POLL_S)
                break
            except subprocess.TimeoutExpired:
                pass
            n, now = rows(), time.monotonic()
            if not pids:
                if n == 0:
                    assert now < first_row_by, f"no trial row within {FIRST_ROW_S} s:\n{err_path.read_text()}"
                    continue
                start, pids = now, {"launcher (router)": proc.pid, **_pids(logs)}
            if now - start >= BUDGET_S and n < TRIALS:  # a run with every trial played ends by itself
                proc.send_signal(signal.SIGTERM)
                stopped, code = True, proc.wait(30)
                break
            if n < TRIALS and (not samples or n >= samples[-1][0] + EVERY):
                assert _pids(logs) == {k: v for k, v in pids.items() if k in CHILDREN}, (
                    f"a child was restarted mid-run (pids {pids}, now {_pids(logs)}):\n{err_path.read_text()}"
                )
                samples.append((n, now - start, {name: _rss_kib(pid) for name, pid in pids.items()}))
                if warm is None and (now - start >= WARMUP * BUDGET_S or n >= WARMUP * TRIALS):
                    warm = len(samples) - 1
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    err = err_path.read_text(errors="replace")
    assert code == (130 if stopped else 0), f"launcher exit status {code}:\n{err}"
    after = samples[warm + 1 :] if warm is not None else []
    assert len(after) >= MIN_SAMPLES, (
        f"too little run to judge: {len(after)} samples after warm-up (at least "
        f"{MIN_SAMPLES}); {samples[-1][0] if samples else 0} trials:\n{err}"
    )
    rows_w, t_w, at_warm = samples[warm]
    rows_end, t_end, _ = samples[-1]
    table = [
        f"soak: echo, 3 agents; warm-up ends at trial {rows_w} ({t_w:.0f} s), last sample at trial "
        f"{rows_end} ({t_end:.0f} s); {len(after)} samples after warm-up; "
        f"{'stopped at the budget' if stopped else 'run complete'}",
        f"{'process':<18} | {'RSS warm-up MiB':>15} | {'max after MiB':>13} | {'ratio':>6}",
    ]
    ratios = {}
    for name, kib in at_warm.items():
        peak = max(s[2][name] for s in after)
        ratios[name] = peak / kib
        table.append(f"{name:<18} | {kib / 1024:>15.1f} | {peak / 1024:>13.1f} | {ratios[name]:>6.3f}")
    print("\n" + "\n".join(table))
    grown = {name: round(r, 3) for name, r in ratios.items() if r > GROWTH}
    assert not grown, f"memory grew beyond {GROWTH}x after warm-up: {grown}\n" + "\n".join(table)
