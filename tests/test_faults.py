"""Fault tolerance of distributed runs: real routers, real processes, SIGKILL mid-run.

Each whole-run test starts `falconet run echo` (3 agents) as a subprocess against a router this test also
uses, waits for observable progress (trial rows over the bus, liveliness tokens coming and going, process
exits; always bounded, never a sleep), kills one child with SIGKILL by the pid the launcher keeps in
OUT/logs/<run>/<name>.pid, and checks that the run completes with every trial once, that the restarted
process is back, and that summary.json's `faults` says what happened. The restart policy itself is checked
on short-lived children that crash or exit on their own.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import queue
import signal

import numpy as np
import pytest
import zenoh
from helpers import Child, Processes, TrialRows, alive, falconet, stop, store_args

from launch.distributed import NO_RESTART, ProcessGroup, Supervisor, restart_args
from policy_store.client import RemoteField, RemoteFieldError
from wire import Keys, Membership, TrialRecord, configure_runtime, make_config

pytestmark = pytest.mark.timeout(120)

AGENTS = ("agent_0", "agent_1", "agent_2")
TRIALS = 60


class Run:
    """`falconet run echo` with 3 agents against `endpoint`, watched through `session` (rows, liveliness)."""

    def __init__(
        self, processes: Processes, session: zenoh.Session, endpoint: str, name: str, policy: str = "replica"
    ) -> None:
        self.out, self.name = processes.directory / "out", name
        self.keys = Keys(f"{name}-s0")
        self.logs = self.out / "logs" / f"{name}-s0"
        self.rows = TrialRows(session, self.keys)
        self.seen: dict[int, TrialRecord] = {}  # rows taken from the bus so far, by trial
        self.members = Membership(session, self.keys.alive_all)
        self.proc = processes.spawn(
            "launcher",
            falconet(
                "run",
                "echo",
                "--option",
                "n_agents=3",
                "--trials",
                str(TRIALS),
                "--out",
                str(self.out),
                "--run",
                name,
                "--connect",
                endpoint,
                "--policy",
                policy,
            ),
        )

    def wait_row(self, trial: int, timeout: float = 60.0) -> None:
        """Until the world has published the row of `trial` (or a later one)."""
        while True:
            row = self.rows.get(timeout=timeout)
            self.seen[row.trial] = row
            if row.trial >= trial:
                return

    def token(self, name: str) -> str:
        return {"store": self.keys.alive_store, "world": self.keys.alive_world}.get(name) or self.keys.alive_agent(
            name.removeprefix("agent-")
        )

    def kill(self, name: str) -> int:
        """SIGKILL the child `name` (store, world, agent-ID); returns its pid once its token is gone."""
        pid = int((self.logs / f"{name}.pid").read_text())
        os.kill(pid, signal.SIGKILL)
        assert not self.members.wait_gone([self.token(name)], 10), f"{name}'s token outlived SIGKILL"
        return pid

    def kill_until_back(self, name: str) -> int:
        """Once trial 20 is played, SIGKILL the child `name` and wait until its restart declares its token
        again; returns the killed pid."""
        self.wait_row(20)
        key = self.token(name)
        seen = self.members.appearances(key)
        pid = self.kill(name)
        assert self.members.wait_reappeared(key, seen, 30), f"{name} never came back"
        return pid

    def finish(self, timeout: float = 90.0) -> dict:
        """The launcher's exit (status 0), the trials (each once) and summary.json's faults."""
        try:
            code = self.proc.wait(timeout)
        finally:
            stop(self.proc)
            self.rows.close()
            self.members.close()
        assert code == 0, self.proc.log()
        with open(self.out / "trials.csv", newline="") as fh:
            assert [int(r["trial"]) for r in csv.DictReader(fh)] == list(range(1, TRIALS + 1))
        summary = json.loads((self.out / "summary.json").read_text())
        (per_seed,) = summary["faults_per_seed"]
        assert per_seed["voided_trials"] == len(per_seed["voids"])
        assert {k: v for k, v in per_seed.items() if k != "voids"} == summary["faults"]
        return per_seed

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")

    def records(self) -> list[dict]:
        return [json.loads(line) for line in (self.logs / "rows.jsonl").read_text().splitlines()]

    def replica_figures(self) -> dict:
        """distributed.json's replica figures of each agent."""
        (world,) = json.loads((self.out / "distributed.json").read_text())["worlds"]
        return world["replica"]


def _check_voids(faults: dict, agents: set[str]) -> None:
    """At most one trial is voided by one fault (none if it struck between two trials), by the agents that
    left; its replay is the trial's only row."""
    assert faults["voided_trials"] <= 1, faults
    for void in faults["voids"]:
        assert set(void["agents"]) <= agents and void["attempt"] >= void["trial"], void


# ---------------------------------------------------------------------------------------------- agents


POLICIES = pytest.mark.parametrize("policy", ["replica", "central"])


@pytest.mark.slow
@pytest.mark.integration
@POLICIES
def test_killed_agent_is_restarted_rejoins_and_the_run_completes(router, processes, policy):
    run = Run(processes, router.session, router.endpoint, f"fa-{policy}", policy)
    pid = run.kill_until_back("agent-agent_1")
    faults = run.finish()
    assert not alive(pid)
    assert faults["agent_restarts"] == {"agent_0": 0, "agent_1": 1, "agent_2": 0}, faults
    assert faults["store_restarts"] == 0 and faults["world_restarts"] == 0
    _check_voids(faults, {"agent_1"})
    assert "joined at trial" in run.log("agent-agent_1")  # a new learner, its state recomputed from the trial number
    world = run.log("world")
    assert "agent 'agent_1' is back" in world
    if faults["voids"]:  # killed during a trial: that attempt is void, and its replay is the trial's row
        (void,) = faults["voids"]
        (replay,) = [r for r in run.records() if r["trial"] == void["trial"]]
        assert replay["voided"] == faults["voids"] and replay["attempt"] == void["attempt"] + 1
    else:  # killed between two trials: the world waited before the next one
        assert "to come back" in world
    # every trial that counts was played by the whole team: the world waited for the restarted agent
    assert all(r["decisions"] == 3 * r["steps"] and r["missing"] == 0 for r in run.records())
    if policy == "replica":  # the new process's replica started from a snapshot of the store's field
        assert run.log("agent-agent_1").count("follows store incarnation") == 2
        assert run.replica_figures()["agent_1"]["snapshots"] >= 1


# ---------------------------------------------------------------------------------------------- store


@pytest.mark.integration
def test_remote_field_retries_once_the_store_is_back_within_its_bound(router, procs):
    """Predicts (blocking and async) that find no store are sent again when a store is back; without one
    they fail after store_wait seconds, naming the reason."""
    keys = Keys("rf-retry")
    s = router.session
    members = Membership(s, keys.alive_store)

    def spawn_store(n: int) -> Child:  # its token comes some 0.3-1 s later (imports, session)
        return procs.start(f"store{n}", "policy_store", *store_args("a"), run=keys.run)

    def kill(store: Child) -> None:
        store.kill()
        store.wait(10)
        assert not members.wait_gone([keys.alive_store], 10)

    state = np.full(4, 0.5)
    field = RemoteField(s, keys, "a", 3, store_wait=30)
    store = spawn_store(1)
    try:
        assert members.wait_for([keys.alive_store], 30) == set()
        assert field.predict(state).shape == (3,)
        kill(store)
        answers: queue.SimpleQueue = queue.SimpleQueue()
        field.predict_async(state, answers.put, answers.put)  # no store: it waits
        store = spawn_store(2)
        assert field.predict(state).shape == (3,)  # sent before the new store is up, then again once it is
        assert answers.get(timeout=30).shape == (3,) and field.retried == 2
        kill(store)
        short = RemoteField(s, keys, "a", 3, store_wait=0.3)
        with pytest.raises(
            RemoteFieldError,
            match=r"no policy store answered .*the store did not come back "
            r"within 0.3 s \(attempt 1 of 6\)",
        ):
            short.predict(state)
        short.predict_async(state, answers.put, answers.put)
        error = answers.get(timeout=10)
        assert isinstance(error, RemoteFieldError) and "did not come back within 0.3 s" in str(error)
        short.close()
    finally:
        field.close()
        members.close()


@pytest.mark.slow
@pytest.mark.integration
@POLICIES
def test_killed_store_is_restarted_and_predicts_are_retried(router, processes, policy):
    run = Run(processes, router.session, router.endpoint, f"fs-{policy}", policy)
    run.kill_until_back("store")
    faults = run.finish()
    assert faults["store_restarts"] == 1 and faults["world_restarts"] == 0
    assert set(faults["agent_restarts"].values()) == {0} and faults["voided_trials"] == 0, faults
    if policy == "replica":
        # the agents decided on their replicas meanwhile; each followed the new store from a snapshot, and
        # the learns it had not acknowledged went again (the store skips those its log had)
        for agent in AGENTS:
            log = run.log(f"agent-{agent}")
            assert "the policy store is back; resynchronising the replica" in log, log[-2000:]
            assert log.count("follows store incarnation") >= 2
        assert "replayed" in run.log("store")
        return
    # the outage was ridden out: agents sent their failed predicts again, or the world its stats query
    retried = [a for a in AGENTS if "sending the predict again" in run.log(f"agent-{a}")]
    assert retried or "the policy store is back, asking again" in run.log("world")
    print(f"store restart: agents that retried a predict: {retried}; missing actions {faults['missing_actions']}")


# ---------------------------------------------------------------------------------------------- world


@pytest.mark.slow
@pytest.mark.integration
@POLICIES
def test_killed_world_resumes_after_its_last_row(router, processes, policy):
    run = Run(processes, router.session, router.endpoint, f"fw-{policy}", policy)
    run.kill_until_back("world")
    faults = run.finish()
    assert faults["world_restarts"] == 1 and faults["store_restarts"] == 0
    assert set(faults["agent_restarts"].values()) == {0}, faults
    assert "resuming after trial" in run.log("world")
    records = run.records()
    attempts = [r["attempt"] for r in records]
    assert attempts == sorted(set(attempts))  # one row per trial, attempts increasing across the restart
    # the trials played before the crash were kept, not played again
    assert all(records[t - 1]["wall_s"] == row.wall_s for t, row in run.seen.items())


# ---------------------------------------------------------------------------------------------- router


@pytest.mark.slow
@pytest.mark.integration
@POLICIES
def test_router_restart_clients_reconnect_and_the_run_completes(processes, free_endpoint, policy):
    """A separate `falconet router` killed and started again on the same port: every client (store, world,
    agents, launcher, this test) reconnects by itself and declares its liveliness token again."""
    endpoint = free_endpoint
    first = processes.spawn("router1", falconet("router", "--listen", endpoint))
    configure_runtime()
    with zenoh.open(make_config("client", [endpoint], [], None, 30.0)) as session:  # waits for the router
        run = Run(processes, session, endpoint, f"fr-{policy}", policy)
        run.wait_row(20)
        tokens = [run.token(n) for n in ("store", "world", *(f"agent-{a}" for a in AGENTS))]
        seen = {k: run.members.appearances(k) for k in tokens}
        first.kill()
        first.wait(10)
        assert not run.members.wait_gone(tokens, 10)  # this session lost the router: every token with it
        processes.spawn("router2", falconet("router", "--listen", endpoint))
        for k in tokens:
            assert run.members.wait_reappeared(k, seen[k], 30), f"{k} never came back"
        faults = run.finish()
        assert set(faults["agent_restarts"].values()) == {0} and faults["store_restarts"] == 0
        assert faults["world_restarts"] == 0, faults
        _check_voids(faults, set(AGENTS))


# ---------------------------------------------------------------------------------------------- policy


def _exits(group: ProcessGroup, events: queue.SimpleQueue, supervisor: Supervisor, timeout: float = 30.0):
    """Yield (child, decision) for every exit, starting the restarts that fall due in between."""
    while True:
        try:
            kind, child = events.get(timeout=supervisor.timeout() if supervisor.pending() else timeout)
        except queue.Empty:
            assert supervisor.pending(), "no child exited in time"
            supervisor.start_due()
            continue
        yield child, supervisor.on_exit(child)


@pytest.mark.integration
def test_restarts_are_bounded_with_backoff_then_the_run_fails(tmp_path, caplog):
    events: queue.SimpleQueue = queue.SimpleQueue()
    group = ProcessGroup(tmp_path, events)
    supervisor = Supervisor(group, max_restarts=2, backoff=0.05)
    group.spawn("crash", "agent", "falconet_no_such_module", ["--id", "x"])
    decisions = []
    with caplog.at_level(logging.WARNING, logger="falconet.launch"):
        for _child, decision in _exits(group, events, supervisor):
            decisions.append(decision)
            if decision:
                break
    assert decisions[:2] == ["", ""]  # two restarts scheduled, then none left
    assert decisions[2].endswith("exited with status 1; not restarted: it was restarted 2 time(s) already, the limit")
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2 and "restart 1 of 2 in 0.05 s" in warnings[0] and "in 0.1 s" in warnings[1]
    assert "exited with status 1" in warnings[0] and "No module named falconet_no_such_module" in warnings[0]
    text = (tmp_path / "crash.log").read_text()
    assert text.count("--- falconet launcher: restart") == 2 and "restart 2 of crash" in text
    assert group.current("crash").args == ["--id", "x"] and not (tmp_path / "crash.pid").exists()


@pytest.mark.integration
def test_exit_0_is_done_and_bad_arguments_are_not_restarted(tmp_path):
    events: queue.SimpleQueue = queue.SimpleQueue()
    group = ProcessGroup(tmp_path, events)
    supervisor = Supervisor(group)
    group.spawn("done", "agent", "this", [])  # prints the Zen of Python, exits 0
    group.spawn("usage", "agent", "json.tool", [])  # --exit-with-parent is a bad argument: exit 2
    got = {}
    for child, decision in _exits(group, events, supervisor):
        got[child.name] = decision
        if len(got) == 2:
            break
    assert got["done"] is None and supervisor.pending() == []
    assert got["usage"].endswith(f"exited with status 2; not restarted ({NO_RESTART[2]})")
    assert supervisor.restarts() == {"done": 0, "usage": 0}


def test_restart_arguments():
    """A restarted store keeps its state (no --fresh); a restarted world resumes; an agent is the same."""
    assert restart_args("store", ["--run", "r", "--fresh", "--snapshot-dir", "d"]) == [
        "--run",
        "r",
        "--snapshot-dir",
        "d",
    ]
    assert restart_args("world", ["--rows", "f"]) == ["--rows", "f", "--resume"]
    assert restart_args("world", ["--rows", "f", "--resume"]) == ["--rows", "f", "--resume"]
    assert restart_args("agent", ["--id", "a"]) == ["--id", "a"]
