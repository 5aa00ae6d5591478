"""A partition: one simulated host's link goes down for 5 s in the middle of a `--hosts 2` run (launch.hosts,
docs/hosts.md; what a partition does: docs/failures.md, "Faults"). Its agents' sessions outlive the link by
the link lease (2 s here, set by a Zenoh config as any run may), the world sees them leave, voids the trial
under way and replays it once they are back, the run completes with no action missing outside the replay, and every learn the
agents made is applied by the store exactly once. Synchronised on the launcher's first progress line; the
5 s are the fault itself."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import time

import pytest
from helpers import falconet
from test_hosts import _namespace_of
from test_two_hosts import REPO, skip_without_namespaces

pytestmark = [pytest.mark.integration, pytest.mark.netns, pytest.mark.slow, pytest.mark.timeout(180)]

TRIALS = 100  # the run goes on well past the cut (after trial 1), which stalls the trial under way
DOWN_S = 5.0  # seconds the link stays down: the fault itself
LEASE_MS = 2000  # Zenoh's link lease: a session is gone this long after its link stops carrying anything


def test_a_host_cut_off_for_five_seconds_voids_its_trial_and_the_run_completes(tmp_path):
    skip_without_namespaces()
    out = tmp_path / "out"
    conf = tmp_path / "lease.json5"
    conf.write_text(f"{{ transport: {{ link: {{ tx: {{ lease: {LEASE_MS}, keep_alive: 4 }} }} }} }}\n")
    # client transport: every link is to the router, so the cut host's agents leave and come back as a whole
    # (over peers the world has been seen to miss one of them leaving); Zenoh's own threads: with one thread
    # a process stalls while its link to the cut host closes, longer than the 2 s lease of its other links
    # (docs/failures.md, "Faults")
    launcher = subprocess.Popen(
        falconet(
            "run", "echo", "--option", "n_agents=4", "--hosts", "2", "--trials", str(TRIALS), "--out", str(out),
            "--run", "partition", "--transport", "client", "--zenoh-config", str(conf),
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env={**os.environ, "FALCONET_ZENOH_RUNTIME": "zenoh"},
    )  # fmt: skip
    try:
        assert launcher.stderr is not None
        for line in launcher.stderr:  # the first progress line: trial 1 is played, every agent is up
            if "] trial " in line:
                break
        logs = out / "logs" / "partition-s0"
        where = {p.stem.removeprefix("agent-"): _namespace_of(int(p.read_text())) for p in logs.glob("agent-*.pid")}
        ns = where["agent_1"]
        cut = {agent for agent, n in where.items() if n == ns}
        veth = f"fh{ns.removeprefix('falconet-')}"  # launch.hosts names the host end after the namespace
        ip_link(veth, "down")  # while the next trials are played
        time.sleep(DOWN_S)  # the partition's length is the fault itself, not a wait for something
        ip_link(veth, "up")
        _, err = launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert launcher.returncode == 0, err
    assert cut == {"agent_1", "agent_3"}  # round-robin: agents 1 and 3 share the second host
    # the run completed: every trial once, in order
    with open(out / "trials.csv", newline="") as fh:
        assert [int(r["trial"]) for r in csv.DictReader(fh)] == list(range(1, TRIALS + 1))
    (world,) = json.loads((out / "distributed.json").read_text())["worlds"]
    # the trial under way was voided by the cut host's agents (the world may see one of them leave a trial
    # later than the other) and played again, with no action missing
    faults = world["faults"]
    assert 1 <= faults["voided_trials"] <= 2, faults
    for void in faults["voids"]:
        assert set(void["agents"]) <= cut and void["trial"] > 1, void
    assert faults["agent_restarts"] == {f"agent_{i}": 0 for i in range(4)}  # nothing crashed: the link failed
    # an agent whose leaving the world saw late (or not at all, when its link came back first) may miss the
    # first steps of the replay; no other trial misses an action
    replayed = {void["trial"] for void in faults["voids"]}
    rows = [json.loads(line) for line in (logs / "rows.jsonl").read_text().splitlines()]
    assert {row["trial"] for row in rows if row["missing"]} <= replayed, faults
    # nothing learned is lost, nothing is applied twice: the store applied exactly the agents' learns
    made = sum(figures["learns"] for figures in world["replica"].values())
    store_log = (logs / "store.log").read_text()
    (applied,) = re.findall(r"stopped \(.*?\): (\d+) learns", store_log)
    assert int(applied) == made > 4 * TRIALS, store_log[-2000:]


def ip_link(veth: str, state: str) -> None:
    subprocess.run(["ip", "link", "set", veth, state], check=True, capture_output=True, timeout=30)
