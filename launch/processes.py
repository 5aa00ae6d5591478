"""Distributed runs: start, watch and stop the router, the store, the world and one process per agent.

`run_distributed(config, ...)` plays every seed of a RunConfig as its own run `<run>-s<seed>` (a fresh store
state per seed), one seed after another:

1. the router: embedded in this process on a free loopback port (or `--listen`), or an existing one
   (`--connect`); this process's session on it subscribes to the world's trial rows and control messages;
2. with subprocess (never fork; each child in its own session so a terminal's Ctrl-C reaches only the
   launcher, which stops them in order): the policy store, one agent node per agent of the domain
   (`env.possible_agents`, minus `remote_agents` that join from elsewhere), and the world server;
3. progress lines from the world's trial rows (trial, moving success, nodes, epsilon, ETA);
4. when the world has finished, the agents (told by the world's control message) and then the store
   (SIGTERM: final snapshot) exit; every child must exit 0.
On an error, Ctrl-C or SIGTERM everything is stopped in order: agents, world, store, then the router; each
with SIGTERM, a bounded wait, then SIGKILL of its process group, so no process is left behind. Children also
stop by themselves when this process disappears (`--exit-with-parent`).

Each child's log is in OUT/logs/<run>/<name>.log; the world also appends its rows to OUT/logs/<run>/rows.jsonl,
from which the seed's SeedResult is built (the bus rows drive the progress lines and are cross-checked).
"""

from __future__ import annotations

import json
import logging
import os
import queue
import secrets
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from launch.config import RunConfig
from launch.results import Progress, SeedResult, TrialRow
from launch.router import Router, local_router
from wire import (Control, Keys, TrialRecord, WireError, callback, check_name, configure_runtime, make_config,
                  payload_bytes)
from world_server.domains import make

log = logging.getLogger("falconet.launch")

STOP_ORDER = ("agent", "world", "store")


class RunFailed(RuntimeError):
    """A distributed run did not complete; the message says which process failed and how."""


@dataclass
class Child:
    name: str
    role: str
    popen: subprocess.Popen
    log_path: Path
    exited: threading.Event = field(default_factory=threading.Event)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(f"    {line}" for line in text[-lines:])


class ProcessGroup:
    """The child processes of one run; `events` receives ("exit", child) when a child ends."""

    def __init__(self, log_dir: Path, events: queue.SimpleQueue) -> None:
        self.log_dir = log_dir
        self.events = events
        self.children: list[Child] = []
        log_dir.mkdir(parents=True, exist_ok=True)

    def spawn(self, name: str, role: str, module: str, args: list[str]) -> Child:
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "wb") as log_file:
            popen = subprocess.Popen([sys.executable, "-m", module, *args, "--exit-with-parent", str(os.getpid())],
                                     stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT,
                                     start_new_session=True, close_fds=True)
        child = Child(name, role, popen, log_path)
        self.children.append(child)

        def wait() -> None:
            popen.wait()
            child.exited.set()
            self.events.put(("exit", child))
        threading.Thread(target=wait, name=f"wait-{name}", daemon=True).start()
        return child

    def of_role(self, role: str) -> list[Child]:
        return [c for c in self.children if c.role == role]

    def stop(self, children: list[Child], timeout: float = 10.0) -> None:
        """SIGTERM, wait up to `timeout`, then SIGKILL the process group; returns when all have exited."""
        live = [c for c in children if c.popen.poll() is None]
        for c in live:
            _signal(c, signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for c in live:
            if not c.exited.wait(max(0.0, deadline - time.monotonic())):
                log.warning("%s (pid %d) did not stop within %g s: SIGKILL", c.name, c.pid, timeout)
                _signal(c, signal.SIGKILL, group=True)
                c.exited.wait(5.0)
        for c in children:   # a child's own children (none expected) go with its process group
            _signal(c, signal.SIGKILL, group=True, quiet=True)

    def stop_all(self, timeout: float = 10.0) -> None:
        for role in STOP_ORDER:
            self.stop(self.of_role(role), timeout)

    def wait_exit(self, children: list[Child], timeout: float) -> list[Child]:
        """Wait (bounded) for children to exit by themselves; returns those still running."""
        deadline = time.monotonic() + timeout
        for c in children:
            c.exited.wait(max(0.0, deadline - time.monotonic()))
        return [c for c in children if not c.exited.is_set()]


def _signal(child: Child, sig: int, group: bool = False, quiet: bool = False) -> None:
    try:
        if group:
            os.killpg(child.pid, sig)   # start_new_session: the child's pid is its process group id
        else:
            child.popen.send_signal(sig)
    except (ProcessLookupError, PermissionError):
        pass
    except OSError as exc:
        if not quiet:
            log.warning("cannot signal %s: %s", child.name, exc)


@dataclass
class DistributedOptions:
    """How a distributed run reaches its processes (the `falconet run` flags of the distributed mode)."""

    connect: list[str] = field(default_factory=list)   # join this router instead of embedding one
    listen: list[str] = field(default_factory=list)    # endpoints of the embedded router (default: free port)
    zenoh_config: str | None = None
    run: str | None = None                             # base run name (default falconet-<random>)
    remote_agents: list[str] = field(default_factory=list)
    join_timeout: float = 60.0
    action_timeout: float = 5.0
    log_level: str = "INFO"                            # of the children (their logs are files)

    def __post_init__(self) -> None:
        self.run = check_name("--run", self.run or f"falconet-{secrets.token_hex(3)}")


def run_distributed(config: RunConfig, options: DistributedOptions | None = None,
                    stream=sys.stderr) -> tuple[list[SeedResult], list[dict]]:
    """Every seed of `config` over the bus, one after another; returns (results, the world's run summaries)."""
    options = options or DistributedOptions()
    world_options = getattr(config, "world_options", config.domain_options)
    env = make(config.domain, **world_options)
    agents = list(env.possible_agents)
    env.close()
    unknown = sorted(set(options.remote_agents) - set(agents))
    if unknown:
        raise ValueError(f"--remote-agents names agents the domain does not have: {', '.join(unknown)} "
                         f"(agents: {', '.join(agents)})")
    out = Path(config.out)
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    router: Router | None = None
    try:
        if options.connect:
            configure_runtime()   # the launcher's own session: callbacks that only enqueue
            session = zenoh.open(make_config("client", options.connect, [], options.zenoh_config, 10.0))
            endpoints = list(options.connect)
        else:
            router = (Router(options.listen, config_file=options.zenoh_config).open() if options.listen
                      else local_router(config_file=options.zenoh_config))
            session, endpoints = router.session, [router.endpoint]
            log.info("router listening on %s", ", ".join(router.listen))
        try:
            results, summaries = [], []
            for seed in config.seed_list:
                result, summary = _run_seed(session, endpoints, config, world_options, agents, seed, options,
                                            out, stream)
                results.append(result)
                summaries.append(summary)
            return results, summaries
        finally:
            if router is None:
                session.close()
    finally:
        if router is not None:
            router.close()
        signal.signal(signal.SIGTERM, previous)


def _raise_interrupt(signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _run_seed(session: zenoh.Session, endpoints: list[str], config: RunConfig, world_options: dict,
              agents: list[str], seed: int, options: DistributedOptions, out: Path,
              stream) -> tuple[SeedResult, dict]:
    run = f"{options.run}-s{seed}"
    keys = Keys(run)
    log_dir = out / "logs" / run
    rows_path = log_dir / "rows.jsonl"
    events: queue.SimpleQueue = queue.SimpleQueue()
    subs = [session.declare_subscriber(keys.trials, callback(
                lambda s: events.put(("row", payload_bytes(s.payload))))),
            session.declare_subscriber(keys.control, callback(
                lambda s: events.put(("control", payload_bytes(s.payload)))))]
    group = ProcessGroup(log_dir, events)
    common = ["--run", run, "--log-level", options.log_level]
    for ep in endpoints:
        common += ["--connect", ep]
    if options.zenoh_config:
        common += ["--zenoh-config", options.zenoh_config]
    progress = Progress(f"{config.domain} seed {seed} (distributed)", config.trials, stream=stream)
    bus_rows: list[TrialRecord] = []
    summary: dict = {}
    try:
        group.spawn("store", "store", "policy_store", [
            *common, "--agents", ",".join(agents), "--sharing", config.sharing,
            "--params", json.dumps(config.params.to_dict()), "--snapshot-dir", str(out / "snapshots" / run),
            "--fresh"])
        for agent in agents:
            if agent not in options.remote_agents:
                group.spawn(f"agent-{agent}", "agent", "agent_node",
                            [*common, "--id", agent, "--join-timeout", str(options.join_timeout)])
        if options.remote_agents:
            print(f"waiting for remote agents {', '.join(options.remote_agents)} of run {run!r}: start each "
                  f"with `falconet agent --connect <router> --run {run} --id ID`", file=stream, flush=True)
        world = group.spawn("world", "world", "world_server", [
            *common, "--domain", config.domain, "--options", json.dumps(world_options), "--seed", str(seed),
            "--trials", str(config.trials), "--rows", str(rows_path), "--join-timeout", str(options.join_timeout),
            "--action-timeout", str(options.action_timeout)])
        log.info("run %s: store, world and %d agent process(es) started; logs in %s", run,
                 len(group.of_role("agent")), log_dir)
        while not (world.exited.is_set() and events.empty()):
            kind, item = events.get()
            if kind == "row":
                try:
                    rec = TrialRecord.decode(item, keys.trials)
                except WireError as exc:
                    log.warning("%s", exc)
                    continue
                bus_rows.append(rec)
                progress.update(_trial_row(rec))
            elif kind == "control":
                try:
                    msg = Control.decode(item, keys.control)
                except WireError as exc:
                    log.warning("%s", exc)
                    continue
                summary = msg.summary
                if msg.command == "abort":
                    summary = {**summary, "abort": msg.reason}
            elif kind == "exit" and item is not world and item.popen.returncode != 0:
                raise RunFailed(_failure(item, f"{item.name} exited with status {item.popen.returncode} "
                                               f"during the run"))
        progress.close()
        if world.popen.returncode != 0:
            reason = summary.get("abort") or f"status {world.popen.returncode}"
            raise RunFailed(_failure(world, f"the world server failed: {reason}"))
        # the world published 'done': the agents exit by themselves, then the store is stopped
        late = group.wait_exit(group.of_role("agent"), timeout=15.0)
        if late:
            log.warning("agents still running after the world finished: %s", ", ".join(c.name for c in late))
        group.stop_all()
        bad = [c for c in group.children if c.popen.returncode != 0]
        if bad:
            raise RunFailed("; ".join(_failure(c, f"{c.name} exited with status {c.popen.returncode}") for c in bad))
    finally:
        group.stop_all()
        for sub in subs:
            sub.undeclare()
    records = _read_rows(rows_path) if rows_path.exists() else bus_rows
    if len(records) != config.trials:
        raise RunFailed(f"run {run}: the world reported {len(records)} of {config.trials} trials")
    if len(bus_rows) != len(records):
        log.warning("run %s: %d of %d trial rows came over the bus", run, len(bus_rows), len(records))
    rows = [_trial_row(r) for r in records]
    result = SeedResult(seed, rows, dict(records[-1].field_nodes), sum(r.steps for r in records),
                        sum(r.decisions for r in records), records[-1].wall_s)
    return result, {"run": run, "seed": seed, **summary}


def _trial_row(rec: TrialRecord) -> TrialRow:
    return TrialRow(rec.seed, rec.trial, rec.success, rec.steps, rec.nodes, rec.epsilon, rec.wall_s)


def _read_rows(path: Path) -> list[TrialRecord]:
    records = []
    with open(path) as fh:
        for n, line in enumerate(fh, 1):
            if line.strip():
                records.append(TrialRecord.from_dict(json.loads(line), f"{path}:{n}"))
    return records


def _failure(child: Child, what: str) -> str:
    tail = child.tail()
    return f"{what} (log {child.log_path})" + (f":\n{tail}" if tail else "")


__all__ = ["run_distributed", "DistributedOptions", "ProcessGroup", "RunFailed", "STOP_ORDER"]
