"""Bus benchmark (`falconet bench bus`): raw Zenoh latencies and the distributed system's step rate, one run.

Three parts, each against a router that this process hosts as the launcher does: raw pub/sub and get latencies
against helper subprocesses (`bench_raw`), the bare step of the system's shape with no falconet code over
clients and over peers, and over peers the message patterns of a replica step and of a relaying world, the
latter also with falconet's work per message (`bench_floor`), and real distributed echo runs in each of
SYSTEM_MODES (`bench_system`); `bench_bus` checks the 3-agent runs against the bare peer floor of the same run.
All use direct callbacks (wire.callback), as every falconet process does. docs/performance.md explains the
numbers.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import queue
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np
import zenoh

from launch.router import local_router
from launch.tools import relay_work
from wire import (
    CALLBACK_CPU_ENV,
    Keys,
    Membership,
    StopFlag,
    TrialRecord,
    add_zenoh_args,
    callback,
    configure_runtime,
    install_signal_handlers,
    make_config,
    payload_bytes,
)

DEFAULT_AGENTS = (1, 3, 8, 16, 32)
TRANSPORTS = ("client", "peer")
SYSTEM_MODES: tuple[tuple[str, dict[str, Any]], ...] = (
    ("central over clients", {"policy": "central", "transport": "client"}),
    ("central over peers", {"policy": "central", "transport": "peer"}),
    ("replica over clients", {"policy": "replica", "transport": "client"}),
    ("replica over peers", {"policy": "replica", "transport": "peer"}),
)
"""The system runs of `falconet bench bus`: (label, DistributedOptions overrides) each."""
STEP_TARGET_X = 2.0
"""Target for 3 agents: the world's step p50 at most this many times the bare peer floor's step p50."""
RATE_TARGET = 0.5
"""Target for 3 agents: env steps/s at least this fraction of the bare peer floor's steps/s."""
FLOOR_PATTERNS = ("bare", "replica", "relay", "relay-work", "relay-binary")
"""The message patterns of the floor (bench_floor): the bare step, and those of a replica step and of a world
relaying learns and deltas, with echo-sized payloads; "relay-work" and "relay-binary": the relay with
falconet's learner, field and domain doing each message's work, encoded with falconet's codec or with fixed
binary layouts (launch.tools.relay_work)."""
BUDGET_PATTERNS = ("bare", "replica", "relay")
"""The message patterns of `falconet bench bus --budget`: each with agents that do a fixed amount of work per
observation (`bench_floor(..., work_us=)`), against the bare 3-agent floor with none."""
BUDGET_AGENTS = 3
"""The team of the budget runs: that of the targets."""
MAX_WORK_US = 1e5
"""The most work per observation (microseconds) a budget run takes: 0.1 s, which already stalls a step."""
OBS_BYTES, ACT_BYTES, LEARNS_BYTES = 144, 66, 141
"""Payload sizes (bytes) of an echo step's observation, action and one agent's learn batch of one learn, as
the system sends them (counted on the bus, 3 and 8 agents, replica over peers)."""


def delta_bytes(n_agents: int) -> int:
    """The size (bytes) of the one delta of an echo step of n agents on a shared field (311 with 3 agents, 467
    with 8, counted like OBS_BYTES)."""
    return 218 + 31 * n_agents


def _helper(argv: list[str]) -> int:
    """The answering side of the raw measurements (python -m launch.tools.bench_bus --helper ...): the echo of the
    raw figures, or with --bare-agent I one bare agent of the floor, with --bare-world N its bare world, with
    --bare-store N the store stand-in of a floor of N agents (--pattern: the floor's message pattern)."""
    p = argparse.ArgumentParser()
    p.add_argument("--helper", action="store_true")
    p.add_argument("--bare-agent", type=int, default=None)
    p.add_argument("--bare-world", type=int, default=None)
    p.add_argument("--bare-store", type=int, default=None)
    p.add_argument("--pattern", choices=FLOOR_PATTERNS, default="bare")
    p.add_argument("--domain", default="echo")  # the domain of the relay-work and relay-binary patterns
    p.add_argument("--work-us", type=float, default=0.0)  # the bytes-only agents' busy work per observation
    p.add_argument("--get-client", action="store_true")
    p.add_argument("--seconds", type=float, default=2.0)
    add_zenoh_args(p)
    args = p.parse_args(argv)
    stop = StopFlag()
    install_signal_handlers(stop)
    configure_runtime()  # like the processes it stands in for
    root = f"bench/{args.run}"
    mode = args.transport or "client"
    with zenoh.open(make_config(mode, args.connect, [], args.zenoh_config, args.connect_timeout)) as session:
        codec = relay_work.CODECS.get(args.pattern)
        if codec is not None and args.bare_agent is not None:
            return relay_work.work_agent(session, root, args.bare_agent, stop, codec, args.domain)
        if codec is not None and args.bare_world is not None:
            members = _floor_members(root, args.bare_world, args.pattern)
            return relay_work.work_world(session, root, args.bare_world, args.seconds, members, codec, args.domain)
        if codec is not None and args.bare_store is not None:
            return relay_work.work_store(session, root, stop, codec, args.domain)
        if args.bare_agent is not None:
            return _bare_agent(session, root, args.bare_agent, stop, args.pattern, args.work_us * 1e-6)
        if args.bare_world is not None:
            return _bare_world(session, root, args.bare_world, args.seconds, args.pattern)
        if args.bare_store is not None:
            return _bare_store(session, root, args.bare_store, stop, args.pattern)
        if args.get_client:
            return _get_client(session, root, args.seconds)
        pong = session.declare_publisher(f"{root}/pong", express=True)

        def on_ping(sample: zenoh.Sample) -> None:
            now = time.monotonic_ns()
            pong.put(sample.payload.to_bytes() + now.to_bytes(8, "little"))

        def on_query(query: zenoh.Query) -> None:
            with query:
                query.reply(query.key_expr, b"r")

        session.declare_subscriber(f"{root}/ping", callback(on_ping))
        session.declare_queryable(f"{root}/rtt", callback(on_query))
        relay_work.serve_until_quit(session, root, "alive", stop, 60.0)
    return 0


def _get_client(session: zenoh.Session, root: str, seconds: float) -> int:
    """Client-to-client get round trips (client -> router -> helper -> router -> client) for `seconds`, to the
    echo helper's queryable; puts the latencies (s) to <root>/client_rtt as JSON."""
    members = Membership(session, f"{root}/alive")
    missing = members.wait_for([f"{root}/alive"], 30.0)
    members.close()
    rtt: list[float] = []
    if not missing:
        querier = session.declare_querier(f"{root}/rtt", timeout=2.0)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t0 = time.perf_counter()
            if not list(querier.get()):
                break
            rtt.append(time.perf_counter() - t0)
    session.put(f"{root}/client_rtt", json.dumps(rtt))
    return 0 if rtt else 1


def _busy(seconds: float) -> None:
    """Spend `seconds` of this thread's CPU time (a stand-in for a decision's work)."""
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


def _bare_agent(
    session: zenoh.Session, root: str, index: int, stop: StopFlag, pattern: str = "bare", work_s: float = 0.0
) -> int:
    """A floor agent: answers every observation on obs/<index> with an action on act/<index>, from the callback
    (like agent_node, with no decoding, learner or store): 8 bytes in the "bare" pattern; in "replica" an
    echo-sized learn batch to the store stand-in first, then an echo-sized action (and it receives the step's
    delta); in "relay" one action of the size of an echo action carrying its learn batch. With `work_s`, each
    observation first costs that much of the callback thread's CPU (seconds; _busy)."""
    act = session.declare_publisher(f"{root}/act/{index}")
    learns = session.declare_publisher(f"{root}/learns/{index}") if pattern == "replica" else None
    if learns is not None:
        session.declare_subscriber(f"{root}/delta", callback(lambda _s: None))
    size = {"replica": ACT_BYTES, "relay": ACT_BYTES + LEARNS_BYTES}.get(pattern, 8)
    action = b"a" * size

    def on_obs(_sample: zenoh.Sample) -> None:
        if work_s:
            _busy(work_s)
        if learns is not None:
            learns.put(b"l" * LEARNS_BYTES)
        act.put(action)

    session.declare_subscriber(f"{root}/obs/{index}", callback(on_obs))
    relay_work.serve_until_quit(session, root, f"bare/{index}", stop)
    return 0


def _bare_store(session: zenoh.Session, root: str, n_agents: int, stop: StopFlag, pattern: str) -> int:
    """The store stand-in of a floor pattern, answering from the callback: in "replica" one delta-sized put to
    every agent once the n learn batches of a step are in, in "relay" one delta-sized answer to the world for
    every message of it (the team's learns of a step)."""
    size = delta_bytes(n_agents)
    if pattern == "replica":
        delta = session.declare_publisher(f"{root}/delta")
        count = [0]
        lock = threading.Lock()

        def on_learns(_sample: zenoh.Sample) -> None:
            with lock:
                count[0] += 1
                if count[0] < n_agents:
                    return
                count[0] = 0
            delta.put(b"d" * size)

        session.declare_subscriber(f"{root}/learns/*", callback(on_learns))
    else:
        out = session.declare_publisher(f"{root}/relay/out")
        session.declare_subscriber(f"{root}/relay/in", callback(lambda _s: out.put(b"d" * size)))
    relay_work.serve_until_quit(session, root, "bare/store", stop)
    return 0


def _bare_world(session: zenoh.Session, root: str, n_agents: int, seconds: float, pattern: str = "bare") -> int:
    """The floor world: puts an observation to each of n bare agents, waits for all n actions, repeats for
    `seconds`; puts {"steps": latencies (s), "cpu_s": its own CPU time over them} to <root>/floor as JSON.

    The observations are 64 bytes in the "bare" pattern and echo-sized in "replica". In "relay" (a world that
    relays the team's learns and the store's deltas) they carry a delta too, and at the start of each step,
    beside them, one message of the team's learn batches goes to the store stand-in, whose one delta-sized
    answer the step waits for as well (the store's round trip overlaps the agents' decisions: its delta goes
    out with the next observations)."""
    relay = pattern == "relay"
    size = {"bare": 64, "replica": OBS_BYTES}.get(pattern, OBS_BYTES + delta_bytes(n_agents))
    obs = [session.declare_publisher(f"{root}/obs/{i}") for i in range(n_agents)]
    learns = b"l" * (LEARNS_BYTES * n_agents)
    to_store = session.declare_publisher(f"{root}/relay/in") if relay else None
    got = threading.Condition()
    count = [0]
    awaited = n_agents + relay  # the actions, and the store's answer

    def on_message(_sample: zenoh.Sample) -> None:
        with got:
            count[0] += 1
            got.notify()

    session.declare_subscriber(f"{root}/act/*", callback(on_message))
    if relay:
        session.declare_subscriber(f"{root}/relay/out", callback(on_message))
    members = Membership(session, f"{root}/bare/*")
    missing = members.wait_for(_floor_members(root, n_agents, pattern), 30.0)
    members.close()
    steps: list[float] = []
    cpu0 = time.process_time()
    if not missing:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            with got:
                count[0] = 0
                t0 = time.perf_counter()
                if to_store is not None:
                    to_store.put(learns)
                for pub in obs:
                    pub.put(b"o" * size)
                if not got.wait_for(lambda: count[0] >= awaited, timeout=2.0):
                    break
                steps.append(time.perf_counter() - t0)
    session.put(f"{root}/floor", json.dumps({"steps": steps, "cpu_s": time.process_time() - cpu0}))
    return 0 if steps else 1


def _floor_members(root: str, n_agents: int, pattern: str) -> list[str]:
    """The liveliness tokens of a floor's agents (and store stand-in) that its world waits for."""
    return [f"{root}/bare/{i}" for i in range(n_agents)] + ([f"{root}/bare/store"] if pattern != "bare" else [])


class _Report:
    """The one JSON message a helper puts to `key` when it is done (subscribed before the helper starts)."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._payloads: list[bytes] = []
        self._done = threading.Event()
        self._sub = session.declare_subscriber(key, callback(self._on_sample))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._payloads.append(sample.payload.to_bytes())
        self._done.set()

    def wait(self, timeout: float, what: str) -> Any:
        if not self._done.wait(timeout):
            raise RuntimeError(f"{what} did not report within {timeout:.0f} s")
        return json.loads(self._payloads[0])

    def close(self) -> None:
        self._sub.undeclare()


def _reap(procs: list[subprocess.Popen]) -> None:
    """Wait for helper processes to exit (they were told to quit); kill any still there after 10 s."""
    for proc in procs:
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _helper_argv(endpoint: str, run: str, transport: str, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "launch.tools.bench_bus",
        "--helper",
        "--connect",
        endpoint,
        "--run",
        run,
        "--transport",
        transport,
        *extra,
    ]


def _run_get_client(
    session: zenoh.Session, endpoint: str, run: str, seconds: float, transport: str = "client"
) -> list[float]:
    """Get round trips from a subprocess (_get_client) to the echo helper, warm-up (first 10%) dropped."""
    report = _Report(session, f"bench/{run}/client_rtt")
    proc = subprocess.Popen(
        _helper_argv(endpoint, run, transport, "--get-client", "--seconds", str(seconds)), stdin=subprocess.DEVNULL
    )
    try:
        rtt = report.wait(seconds + 60.0, "the get client")
        if not rtt:
            raise RuntimeError("the get client got no reply")
        return rtt[len(rtt) // 10 :]
    finally:
        report.close()
        _reap([proc])


def bench_floor(
    session: zenoh.Session,
    endpoint: str,
    n_agents: int,
    seconds: float,
    transport: str = "client",
    pattern: str = "bare",
    domain: str = "echo",
    work_us: float = 0.0,
) -> dict[str, Any]:
    """The bare step of the system's shape ("bare": without falconet code): a world process puts one observation
    to each of n agent processes and waits for their n actions (no store, no learner, no codec), all of them Zenoh
    clients of the router or peers linked directly (`transport`). It bounds from below what any design of this
    shape (one process per agent, one world) can reach over that transport. The first 10% of steps are
    dropped as warm-up. On Linux, also the CPU time per step of each of its processes (world, agents, this
    process: the router, and the store stand-in), over every step.

    `pattern` (FLOOR_PATTERNS): "bare" as above; "replica" and "relay" add a store stand-in process and the
    messages of a replica step or of a world relaying learns and deltas, with echo-sized payloads (_bare_agent,
    _bare_store, _bare_world): the floor of each design; "relay-work" and "relay-binary" the relay with falconet's
    work per message on `domain`'s world and field (launch.tools.relay_work). `work_us` (bare, replica and relay):
    every agent first spends that many microseconds of CPU on each observation, a decision's work."""
    if pattern not in FLOOR_PATTERNS:
        raise ValueError(f"pattern must be one of {', '.join(FLOOR_PATTERNS)}, got {pattern!r}")
    if (work_us and pattern not in BUDGET_PATTERNS) or not 0 <= work_us <= MAX_WORK_US:
        raise ValueError(
            f"work_us must lie in [0, {MAX_WORK_US:g}] and needs a pattern of {BUDGET_PATTERNS}, got {work_us!r}"
        )
    run = f"floor{n_agents}{transport[0]}{pattern}-{int(time.time() * 1e3) % 10**8}"
    root = f"bench/{run}"
    base = _helper_argv(endpoint, run, transport, "--pattern", pattern, "--domain", domain, "--work-us", str(work_us))
    report = _Report(session, f"{root}/floor")
    procs = [subprocess.Popen(base + ["--bare-agent", str(i)], stdin=subprocess.DEVNULL) for i in range(n_agents)]
    if pattern != "bare":
        procs.append(subprocess.Popen(base + ["--bare-store", str(n_agents)], stdin=subprocess.DEVNULL))
    try:
        members = Membership(session, f"{root}/bare/*")
        missing = members.wait_for(_floor_members(root, n_agents, pattern), 30.0)
        members.close()
        if missing:
            raise RuntimeError(f"bare agents did not come up within 30 s: {sorted(missing)}")
        cpu0 = [_cpu_s("self")] + [_cpu_s(p.pid) for p in procs]  # the agents are idle until the world starts
        procs.append(
            subprocess.Popen(
                base + ["--bare-world", str(n_agents), "--seconds", str(seconds)], stdin=subprocess.DEVNULL
            )
        )
        floor = report.wait(seconds + 60.0, f"the bare floor run with {n_agents} agent(s)")
        cpu1 = [_cpu_s("self")] + [_cpu_s(p.pid) for p in procs[:-1]]
        all_steps = floor["steps"]
        if not all_steps:
            raise RuntimeError(f"the bare floor run with {n_agents} agent(s) timed out on a step")
        steps = all_steps[len(all_steps) // 10 :]
        out: dict[str, Any] = {"transport": transport, "pattern": pattern, "agents": n_agents, "work_us": work_us}
        out.update(_pct(steps))
        if "env_steps" in floor:  # a world with work between steps: its env steps over the whole run
            out["steps_per_s"] = floor["env_steps"] / floor["wall_s"]
        else:
            out["steps_per_s"] = len(steps) / sum(steps)
        if None not in cpu0 + cpu1:
            used = [b - a for a, b in zip(cast(list[float], cpu0), cast(list[float], cpu1))]
            per_step = {
                "world_ms": floor["cpu_s"],
                "store_ms": sum(used[1 + n_agents :]),
                "agents_ms": sum(used[1 : 1 + n_agents]),
                "router_ms": used[0],
            }
            cpu = {k: 1e3 * v / len(all_steps) for k, v in per_step.items()}
            out["cpu_per_step"] = {**cpu, "total_ms": sum(cpu.values())}
        return out
    finally:
        session.put(f"{root}/quit", b"q")
        report.close()
        _reap(procs)


def _pct(values: list[float]) -> dict[str, float]:
    a = np.array(values) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "n": int(a.size)}


def bench_raw(session: zenoh.Session, endpoint: str, seconds: float) -> dict[str, Any]:
    """pub->sub one way and get round trips against a helper subprocess, `seconds` each.

    pub -> sub one way: this process puts a ping carrying time.monotonic_ns() (CLOCK_MONOTONIC, shared by all
    processes of the machine); the helper's subscriber answers with a pong carrying its receive time. One way
    = receive - send; the next ping goes once the pong is back (no queueing). Get round trips: from the router's
    own session to the helper's queryable, which replies at once (2 link crossings), and R, the same get from a
    second client process (client -> router -> helper -> router -> client, 4 crossings): the cheapest round
    trip any two falconet processes (all clients) can make.
    """
    run, root, helper = _start_helper(session, endpoint, "raw", "client")
    try:
        pongs: list[bytes] = []
        got = threading.Condition()

        def on_pong(sample: zenoh.Sample) -> None:
            with got:
                pongs.append(sample.payload.to_bytes())
                got.notify()

        sub = session.declare_subscriber(f"{root}/pong", callback(on_pong))
        ping = session.declare_publisher(f"{root}/ping", express=True)
        one_way, pubsub_rtt = [], []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t0 = time.monotonic_ns()
            with got:
                ping.put(t0.to_bytes(8, "little"))
                if not got.wait_for(lambda: pongs, timeout=2.0):
                    raise RuntimeError("no pong within 2 s")
                payload = pongs.pop()
            t2 = time.monotonic_ns()
            one_way.append((int.from_bytes(payload[8:16], "little") - t0) / 1e9)
            pubsub_rtt.append((t2 - t0) / 1e9)
        sub.undeclare()
        querier = session.declare_querier(f"{root}/rtt", timeout=2.0)
        get_rtt = []
        cpu0 = (_cpu_s("self"), _cpu_s(helper.pid))
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            sent = time.perf_counter()
            replies = list(querier.get())
            get_rtt.append(time.perf_counter() - sent)
            if not replies:
                raise RuntimeError("get without reply")
        cpu1 = (_cpu_s("self"), _cpu_s(helper.pid))
        client_rtt = _run_get_client(session, endpoint, run, seconds)
        session.put(f"{root}/quit", b"q")
        result = {
            "pubsub_one_way": _pct(one_way),
            "pubsub_round_trip": _pct(pubsub_rtt),
            "router_get_round_trip": _pct(get_rtt),
            "get_round_trip": _pct(client_rtt),
            "peer_get_round_trip": _pct(_peer_get(session, endpoint, seconds)),
        }
        if None not in cpu0 + cpu1:  # CPU of one get round trip: querier + router (this process) and helper
            (me0, helper0), (me1, helper1) = cast(tuple[float, float], cpu0), cast(tuple[float, float], cpu1)
            result["router_get_round_trip"]["cpu_ms"] = 1e3 * (me1 - me0 + helper1 - helper0) / len(get_rtt)
        return result
    finally:
        _reap([helper])


def _start_helper(
    session: zenoh.Session, endpoint: str, prefix: str, transport: str
) -> tuple[str, str, subprocess.Popen]:
    """Start the echo helper as a `transport` session on a fresh run name `prefix<n>`, and wait (30 s at most)
    until it is up; returns the run, its key root bench/<run> and the helper process."""
    run = f"{prefix}{int(time.time() * 1e3) % 10**8}"
    root = f"bench/{run}"
    helper = subprocess.Popen(_helper_argv(endpoint, run, transport), stdin=subprocess.DEVNULL)
    members = Membership(session, f"{root}/alive")
    up = not members.wait_for([f"{root}/alive"], 30.0)
    members.close()
    if not up:
        helper.kill()
        helper.wait(5)
        raise RuntimeError(f"{transport} bench helper did not come up within 30 s")
    return run, root, helper


def _peer_get(session: zenoh.Session, endpoint: str, seconds: float) -> list[float]:
    """Get round trips between two peer processes linked directly (the echo helper and a get client, both
    peers of the router): the peer counterpart of R."""
    run, root, helper = _start_helper(session, endpoint, "rawp", "peer")
    try:
        return _run_get_client(session, endpoint, run, seconds, transport="peer")
    finally:
        session.put(f"{root}/quit", b"q")
        _reap([helper])


_CLOCK_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _cpu_s(pid: int | str) -> float | None:
    """User + system CPU seconds of a process (Linux /proc), None if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / _CLOCK_TICK
    except (OSError, IndexError, ValueError):
        return None


def _switches(pid: int | str) -> int:
    """Context switches (voluntary and not) of every thread of a process so far (Linux /proc; 0 if it is gone):
    each is a wake-up or a preemption, what a lock-step message costs beyond its Python."""
    total = 0
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return 0
    for task in tasks:
        try:
            for line in (task / "status").read_text().splitlines():
                if "ctxt_switches:" in line:
                    total += int(line.split()[1])
        except (OSError, IndexError, ValueError):
            continue
    return total


_ROLES = {"policy_store": "store", "world_server": "world", "agent_node": "agents"}
"""The role of a falconet process by the module it runs."""


def _role(pid: int) -> str:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return "other"
    module = argv[argv.index("-m") + 1] if "-m" in argv[:-1] else ""
    return _ROLES.get(module, "other")


def _callback_cpu_per_step(directory: Path, env_steps: int) -> dict[str, float]:
    """The CPU of the Zenoh callbacks of every process of a run, by role, per env step (`<role>_ms`), from the
    files its processes wrote at exit (CALLBACK_CPU_ENV): the part of each process's CPU that is falconet's
    Python (the puts it makes included; the world's main thread is not a callback and is not in it)."""
    totals: dict[str, float] = {}
    for path in directory.glob("*.json"):
        try:
            data = json.loads(path.read_text())
            role = _ROLES.get(Path(data["argv0"]).parent.name, "other")
            cpu = sum(float(cpu_s) for _calls, cpu_s in data["callbacks"].values())
        except (OSError, ValueError, KeyError, TypeError):
            continue
        totals[role] = totals.get(role, 0.0) + cpu
    return {f"{role}_ms": 1e3 * cpu / env_steps for role, cpu in sorted(totals.items())} if env_steps else {}


def _cpu_snapshot() -> dict[str, float]:
    """CPU seconds of this process ("router") and of its children by role, and their context switches
    (`<role>_switches`)."""
    me = os.getpid()
    out = {"router": _cpu_s("self") or 0.0, "router_switches": float(_switches("self"))}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) != me:
                continue
        except (OSError, IndexError, ValueError):
            continue
        cpu = _cpu_s(entry.name)
        if cpu is not None:
            role = _role(int(entry.name))
            out[role] = out.get(role, 0.0) + cpu
            out[f"{role}_switches"] = out.get(f"{role}_switches", 0.0) + _switches(entry.name)
    return out


class _CpuPerStep:
    """CPU per env step of every process of a run, between its first and its last trial row, and their context
    switches per env step (Linux only)."""

    def __init__(self, session: zenoh.Session, run: str, trials: int) -> None:
        self.trials = trials
        self.rows: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self.result: dict[str, float] = {}
        self.switches: dict[str, float] = {}  # context switches per env step, by role
        self._sub = session.declare_subscriber(
            Keys(run).trials, callback(lambda smp: self.rows.put(payload_bytes(smp.payload)))
        )
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        start: dict[str, float] | None = None
        t0 = 0.0  # set with `start`, at the first trial row
        steps = 0
        while True:
            try:
                rec = TrialRecord.decode(self.rows.get(timeout=600), "trials")
            except (queue.Empty, ValueError):
                return
            if start is None:
                start, t0 = _cpu_snapshot(), time.perf_counter()
                continue
            steps += rec.steps
            if rec.trial >= self.trials:
                end, wall = _cpu_snapshot(), time.perf_counter() - t0
                used = {k: max(0.0, end.get(k, 0.0) - start.get(k, 0.0)) for k in end}
                cpu = {k: v for k, v in used.items() if not k.endswith("_switches")}
                total = sum(cpu.values())
                self.result = {
                    **{f"{k}_ms": 1e3 * v / steps for k, v in cpu.items()},
                    "total_ms": 1e3 * total / steps,
                    "cores_busy": total / wall,
                    "steps": steps,
                }
                self.switches = {k[:-9]: v / steps for k, v in used.items() if k.endswith("_switches")}
                return

    def close(self) -> dict[str, float]:
        self._thread.join(timeout=10)
        self._sub.undeclare()
        return self.result


def bench_system(
    n_agents: int,
    trials: int,
    out: Path,
    endpoint: str,
    session: zenoh.Session | None = None,
    mode: tuple[str, dict[str, Any]] = SYSTEM_MODES[-1],
) -> dict[str, Any]:
    """One distributed echo run with n agents through the given router, with the DistributedOptions overrides
    of `mode` (label, overrides); the world's step figures (and, given the router's session on Linux, the CPU
    per env step of every process).

    The echo world keeps the learners' fields tiny, so a step costs the bus, not the engine. The figures are
    the world's step latency (observations out -> every action in) p50/p99, env steps/s and decisions/s over
    the seed's trials, and the CPU time every process used per env step (from /proc, between the first and the
    last trial row; "router" is this process: the embedded router and the launcher's bookkeeping).
    """
    from launch.config import RunConfig
    from launch.distributed import DistributedOptions, run_distributed

    label, overrides = mode
    tag = f"{n_agents}-{''.join(c for c in label if c.isalnum())}"
    config = RunConfig(
        "echo",
        trials=trials,
        seeds=1,
        mode="distributed",
        out=str(out / f"echo-{tag}"),
        domain_options={"n_agents": n_agents},
    )
    options = DistributedOptions(**{"connect": [endpoint], "run": f"bench{tag}", "log_level": "WARNING", **overrides})
    cpu = (
        _CpuPerStep(session, f"{options.run}-s0", trials)
        if session is not None and trials >= 2 and Path("/proc/self/stat").exists()
        else None
    )
    timings = out / f"callbacks-{tag}"
    timings.mkdir(parents=True, exist_ok=True)
    os.environ[CALLBACK_CPU_ENV] = str(timings)  # the run's processes inherit it
    try:
        _, summaries = run_distributed(config, options, stream=io.StringIO())
    finally:
        del os.environ[CALLBACK_CPU_ENV]
    s = summaries[0]
    cpu_per_step = cpu.close() if cpu is not None else {}
    switches = cpu.switches if cpu is not None else {}
    return {
        "mode": label,
        "options": overrides,
        "agents": n_agents,
        "trials": trials,
        "env_steps": s["env_steps"],
        "missing": s["missing"],
        "step_p50_ms": s["step_p50_ms"],
        "step_p99_ms": s["step_p99_ms"],
        "env_steps_per_s": s["env_steps_per_s"],
        "decisions_per_s": s["decisions_per_s"],
        "cpu_per_step": cpu_per_step,
        "cpu_per_decision": per_decision(cpu_per_step, s["decisions_per_s"] / s["env_steps_per_s"]),
        "switches_per_step": switches,
        "callback_cpu_per_step": _callback_cpu_per_step(timings, s["env_steps"]),
    }


def per_decision(cpu_per_step: dict[str, float], decisions_per_step: float) -> dict[str, float]:
    """The CPU per env step of each process (`<role>_ms`, `total_ms`) divided by the decisions of a step."""
    if not cpu_per_step or decisions_per_step <= 0:
        return {}
    return {k: v / decisions_per_step for k, v in cpu_per_step.items() if k.endswith("_ms")}


def bench_bus(
    agents: tuple[int, ...] = DEFAULT_AGENTS,
    seconds: float = 2.0,
    trials: int = 200,
    modes: tuple[tuple[str, dict[str, Any]], ...] = SYSTEM_MODES,
    budget: tuple[float, ...] = (),
) -> dict[str, Any]:
    """The raw, floor (clients and peers) and system (each of `modes`) measurements, and the 3-agent runs
    against STEP_TARGET_X and RATE_TARGET of the bare peer floor. With `budget` (microseconds), also each of
    BUDGET_PATTERNS with BUDGET_AGENTS agents doing that much work per observation (bench_budget)."""
    machine = _machine()  # before the bench adds its own load
    router = local_router()
    session = cast(zenoh.Session, router.session)  # an open router has its session
    try:
        raw = bench_raw(session, router.endpoint, seconds)
        floor = [bench_floor(session, router.endpoint, n, seconds, t) for t in TRANSPORTS for n in agents]
        floor += [
            bench_floor(session, router.endpoint, n, seconds, "peer", p) for p in FLOOR_PATTERNS[1:] for n in agents
        ]
        with tempfile.TemporaryDirectory(prefix="falconet-bench-") as tmp:
            system = [bench_system(n, trials, Path(tmp), router.endpoint, session, m) for m in modes for n in agents]
        budget_rows = bench_budget(session, router.endpoint, budget, seconds) if budget else []
    finally:
        router.close()
    targets: dict[str, Any] = {}
    bare = next((f for f in floor if f["agents"] == 3 and f["transport"] == "peer" and f["pattern"] == "bare"), None)
    if bare is not None:
        targets = {
            "floor_step_p50_ms": bare["p50_ms"],
            "floor_steps_per_s": bare["steps_per_s"],
            "step_ratio_max": STEP_TARGET_X,
            "rate_ratio_min": RATE_TARGET,
            "modes": {},
        }
        targets["patterns"] = {  # what each design's message pattern alone costs against the target's floor
            f["pattern"]: {
                "step_p50_ms": f["p50_ms"],
                "steps_per_s": f["steps_per_s"],
                **against_floor(f["p50_ms"], f["steps_per_s"], bare),
                "cpu_ratio": f["cpu_per_step"]["total_ms"] / bare["cpu_per_step"]["total_ms"]
                if "cpu_per_step" in f and "cpu_per_step" in bare
                else None,
            }
            for f in floor
            if f["agents"] == 3 and f["transport"] == "peer" and f["pattern"] != "bare"
        }
        for s in system:
            if s["agents"] == 3:
                targets["modes"][s["mode"]] = {
                    "step_p50_ms": s["step_p50_ms"],
                    "env_steps_per_s": s["env_steps_per_s"],
                    **against_floor(s["step_p50_ms"], s["env_steps_per_s"], bare),
                }
    return {"raw": raw, "floor": floor, "system": system, "targets": targets, "machine": machine, "budget": budget_rows}


def against_floor(step_p50_ms: float, steps_per_s: float, bare: dict[str, Any]) -> dict[str, Any]:
    """A run's step p50 and rate as multiples of the bare floor row `bare`, and whether each meets its target
    (step_ratio <= STEP_TARGET_X, rate_ratio >= RATE_TARGET)."""
    step_ratio, rate_ratio = step_p50_ms / bare["p50_ms"], steps_per_s / bare["steps_per_s"]
    return {
        "step_ratio": step_ratio,
        "step_ok": step_ratio <= STEP_TARGET_X,
        "rate_ratio": rate_ratio,
        "rate_ok": rate_ratio >= RATE_TARGET,
    }


def bench_budget(
    session: zenoh.Session, endpoint: str, work_us: tuple[float, ...], seconds: float
) -> list[dict[str, Any]]:
    """How much work per decision the targets leave: the bare BUDGET_AGENTS-agent peer floor, then each of
    BUDGET_PATTERNS with agents that spend each of `work_us` (microseconds of CPU) on every observation, each row
    with its step and rate against that bare floor and whether both targets hold. No world or store work is
    added, so each row bounds what a design of that message pattern can spend per decision."""
    bare = bench_floor(session, endpoint, BUDGET_AGENTS, seconds, "peer")
    rows = [bare]
    for pattern in BUDGET_PATTERNS:
        for work in work_us:
            row = bench_floor(session, endpoint, BUDGET_AGENTS, seconds, "peer", pattern, work_us=work)
            rows.append({**row, **against_floor(row["p50_ms"], row["steps_per_s"], bare)})
    return rows


def _machine() -> str:
    import os
    from importlib.metadata import version

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        f"{platform.platform()}; {os.cpu_count()} logical cores; load average {load:.1f} at start; "
        f"Python {platform.python_version()}; eclipse-zenoh {version('eclipse-zenoh')}"
    )


def _by_role(
    title: str,
    rows: list[tuple[dict[str, Any], dict[str, float]]],
    suffix: str,
    fmt: str = "6.3f",
    extra: Callable[[dict[str, float]], str] | None = None,
) -> list[str]:
    """A table of one figure per process role (`<role><suffix>` of each run's figures) and its total
    (`total<suffix>`, else their sum), a line per system run, after a blank line and `title`."""
    lines = ["", title]
    for s, c in rows:
        cells = [c.get(f"{role}{suffix}", 0.0) for role in ("world", "store", "agents", "router")]
        cells.append(c.get(f"total{suffix}", sum(cells)))
        text = " | ".join(format(v, fmt) for v in cells)
        lines.append(f"  {s['agents']:>2} agent(s), {s['mode']:<24} {text}{extra(c) if extra else ''}")
    return lines


def format_bus(result: dict[str, Any]) -> str:
    raw, lines = result["raw"], []
    lines.append("raw Zenoh through the Python router (ms)      p50      p99")
    for name, label in (
        ("pubsub_one_way", "router -> client pub -> sub, one way"),
        ("pubsub_round_trip", "router -> client -> router pub/sub"),
        ("router_get_round_trip", "get, router -> client -> router"),
        ("get_round_trip", "get, client -> router -> client (R)"),
        ("peer_get_round_trip", "get, peer -> peer, direct link"),
    ):
        if name in raw:
            lines.append(f"  {label:<40} {raw[name]['p50_ms']:7.3f}  {raw[name]['p99_ms']:7.3f}")
    if "cpu_ms" in raw["router_get_round_trip"]:
        cpu = raw["router_get_round_trip"]["cpu_ms"]
        lines.append(f"  CPU of one router -> client get, all processes: {cpu:.3f} ms")
    lines.append("")
    lines.append("floor step: world -> N agents -> world (relay-*: with work)   step p50 ms | step p99 ms | steps/s")
    for f in result.get("floor", []):
        label = _floor_label(f)
        lines.append(
            f"  {f['agents']:>2} agent(s), {label:<42} {f['p50_ms']:11.3f} | {f['p99_ms']:11.3f} | "
            f"{f['steps_per_s']:7,.0f}"
        )
    cpu_floor = [f for f in result.get("floor", []) if f.get("cpu_per_step")]
    if cpu_floor:
        lines.append("")
        lines.append("CPU per floor step (ms)                      world | agents |  store | router |  total")
        for f in cpu_floor:
            c = f["cpu_per_step"]
            lines.append(
                f"  {f['agents']:>2} agent(s), {_floor_label(f):<27} {c['world_ms']:6.3f} | "
                f"{c['agents_ms']:6.3f} | {c['store_ms']:6.3f} | {c['router_ms']:6.3f} | {c['total_ms']:6.3f}"
            )
    lines.append("")
    lines.append(
        "system: echo domain, distributed          step p50 ms | step p99 ms | env steps/s | decisions/s | missing"
    )
    for s in result["system"]:
        lines.append(
            f"  {s['agents']:>2} agent(s), {s['mode']:<24} {s['step_p50_ms']:11.3f} | {s['step_p99_ms']:11.3f} | "
            f"{s['env_steps_per_s']:11,.0f} | {s['decisions_per_s']:11,.0f} | {s['missing']:>7}"
        )
    system = result["system"]
    cpu_rows = [(s, s["cpu_per_step"]) for s in system if s.get("cpu_per_step")]
    if cpu_rows:
        lines += _by_role(
            "CPU per env step (ms)                   world |  store | agents | router |  total | cores busy",
            cpu_rows,
            "_ms",
            "6.3f",
            lambda c: f" | {c['cores_busy']:5.2f} of {os.cpu_count()}",
        )
        rows = [(s, s["cpu_per_decision"]) for s in system if s.get("cpu_per_decision")]
        lines += _by_role(
            "CPU per decision (ms)                   world |  store | agents | router |  total", rows, "_ms"
        )
    callback_rows = [(s, s["callback_cpu_per_step"]) for s in system if s.get("callback_cpu_per_step")]
    if callback_rows:
        lines.append("")
        lines.append("CPU per env step in falconet's callbacks (ms; the world's main thread not included)")
        lines.append("                                         world |  store | agents")
        for s, c in callback_rows:
            lines.append(
                f"  {s['agents']:>2} agent(s), {s['mode']:<24} "
                + " | ".join(f"{c.get(f'{role}_ms', 0.0):6.3f}" for role in ("world", "store", "agents"))
            )
    switch_rows = [(s, s["switches_per_step"]) for s in system if s.get("switches_per_step")]
    if switch_rows:
        title = "context switches per env step            world |  store | agents | router |  total"
        lines += _by_role(title, switch_rows, "", "6.1f")
    t = result["targets"]
    if t:
        ok = lambda flag: "PASS" if flag else "FAIL"  # noqa: E731
        lines.append("")
        lines.append(
            f"targets (3 agents), against the bare 3-agent peer step of this run: p50 {t['floor_step_p50_ms']:.3f} ms, "
            f"{t['floor_steps_per_s']:,.0f} steps/s"
        )
        for pattern, r in t.get("patterns", {}).items():
            cpu = f"; CPU per step {r['cpu_ratio']:.2f}x the floor's" if r["cpu_ratio"] is not None else ""
            lines.append(
                f"  {'floor, ' + pattern + ' pattern':<27} step p50 {r['step_p50_ms']:.3f} ms = {r['step_ratio']:.2f}x "
                f"the floor; {r['steps_per_s']:,.0f} steps/s = {100 * r['rate_ratio']:.1f}% of the floor's rate{cpu}"
            )
        for label, m in t["modes"].items():
            lines.append(
                f"  {label:<27} step p50 {m['step_p50_ms']:.3f} ms = {m['step_ratio']:.2f}x the floor "
                f"(target <= {t['step_ratio_max']:g}x): {ok(m['step_ok'])}; {m['env_steps_per_s']:,.0f} env steps/s = "
                f"{100 * m['rate_ratio']:.1f}% of the floor's rate (target >= {100 * t['rate_ratio_min']:.0f}%): "
                f"{ok(m['rate_ok'])}"
            )
    if result.get("budget"):
        lines += ["", *format_budget(result["budget"])]
    lines.append(f"machine: {result['machine']}")
    return "\n".join(lines)


def format_budget(rows: list[dict[str, Any]]) -> list[str]:
    """The lines of bench_budget's table: the bare floor, then a line per pattern and work."""
    bare = rows[0]
    lines = [
        f"budget ({BUDGET_AGENTS} agents, peers): work per observation in every agent, against the bare floor "
        f"of {bare['p50_ms']:.3f} ms, {bare['steps_per_s']:,.0f} steps/s",
        "  pattern    work µs | step p50 ms |   x floor | steps/s | % of floor's rate | CPU per step ms | targets",
    ]
    for r in rows[1:]:
        cpu = r.get("cpu_per_step", {}).get("total_ms", float("nan"))
        lines.append(
            f"  {r['pattern']:<9} {r['work_us']:8.0f} | {r['p50_ms']:11.3f} | {r['step_ratio']:8.2f}x | "
            f"{r['steps_per_s']:7,.0f} | {100 * r['rate_ratio']:16.1f}% | {cpu:15.3f} | "
            f"{'both hold' if r['step_ok'] and r['rate_ok'] else 'missed'}"
        )
    return lines


def _floor_label(f: dict[str, Any]) -> str:
    pattern = f.get("pattern", "bare")
    return f"{f['transport']}s" + ("" if pattern == "bare" else f", {pattern} pattern")


def bus_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="falconet bench bus", description="Raw Zenoh latencies and the distributed system's step rate."
    )
    p.add_argument(
        "--agents", type=int, nargs="+", default=list(DEFAULT_AGENTS), help="team sizes (default 1 3 8 16 32)"
    )
    p.add_argument("--seconds", type=float, default=2.0, help="seconds per raw measurement (default 2)")
    p.add_argument("--trials", type=int, default=200, help="echo trials (10 steps each) per team size (default 200)")
    p.add_argument(
        "--budget",
        type=float,
        nargs="+",
        default=[],
        metavar="US",
        help=f"also the floor patterns {', '.join(BUDGET_PATTERNS)} with {BUDGET_AGENTS} agents that each spend US "
        "microseconds of CPU on every observation, against the targets (docs/performance.md, 'The budget per "
        "decision')",
    )
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the numbers to FILE")
    args = p.parse_args(argv)
    if any(n < 1 for n in args.agents) or args.seconds <= 0 or args.trials < 1:
        raise ValueError("--agents, --seconds and --trials must be positive")
    if any(not 0 < w <= MAX_WORK_US for w in args.budget):
        raise ValueError(f"--budget values must lie in (0, {MAX_WORK_US:g}] microseconds, got {args.budget}")
    result = bench_bus(tuple(args.agents), args.seconds, args.trials, budget=tuple(args.budget))
    print(format_bus(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    if "--helper" in sys.argv[1:]:
        sys.exit(_helper(sys.argv[1:]))
    sys.exit(bus_main())
