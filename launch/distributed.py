"""Distributed runs: start, watch and stop the router, the store, the world and one process per agent, restart
the children that fail, and resume an interrupted run. The entry points are `run_distributed` and `resume_run`;
the launch sequence is in docs/distributed.md, "Walk-through on one host", supervision and resume in
docs/failures.md, "Supervision" and "Resume"."""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from launch.checkpoint import read_run, start_run, write_run
from launch.config import RunConfig
from launch.hosts import MAX_HOSTS, Host, Hosts, HostsError
from launch.results import WINDOW, Progress, SeedResult, TrialsCsvRow
from launch.router import Router, free_port, local_router
from launch.secure import SecureSetup
from policy_store import aot
from policy_store.replica import replica_figures
from wire import (
    TRANSPORTS,
    Control,
    Keys,
    TrialRecord,
    WireError,
    callback,
    check_name,
    configure_runtime,
    default_transport,
    is_loopback,
    make_config,
    payload_bytes,
)
from wire.cli import DEFAULTS, POLICIES, Exit
from wire.codec import MAX_NUMBER, MAX_SEED
from wire.invalid import InvalidMessages
from world_server.domains import make
from world_server.server import check_wire_limits

log = logging.getLogger("falconet.launch")

STOP_ORDER = ("agent", "world", "store")


class RunFailed(RuntimeError):
    """A distributed run did not complete; the message says which process failed and how."""


# exit statuses a restart would only repeat
NO_RESTART: dict[int, str] = {
    Exit.USAGE: "bad arguments, or files it cannot start from",
    Exit.NEVER_CAME: "what it waited for never came",
}


@dataclass
class Child:
    """One incarnation of a child process; `restarts` counts the incarnations before it."""

    name: str
    role: str
    popen: subprocess.Popen
    log_path: Path
    module: str = ""
    args: list[str] = field(default_factory=list)
    restarts: int = 0
    prefix: list[str] = field(default_factory=list)  # runs `python -m module` inside it (ip netns exec NS)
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

    def __init__(self, log_dir: Path, events: queue.SimpleQueue, append: bool = False) -> None:
        self.log_dir = log_dir
        self.events = events
        self.append = append  # a resumed run: first incarnations append to the logs too, after a marker
        self.children: list[Child] = []
        log_dir.mkdir(parents=True, exist_ok=True)

    def spawn(
        self,
        name: str,
        role: str,
        module: str,
        args: list[str],
        restarts: int = 0,
        note: str = "",
        prefix: list[str] | None = None,
    ) -> Child:
        """Start `[prefix] python -m module args`; a restart (restarts > 0) replaces the child of that name and appends
        to its log after a marker line (`note`), as does every start of a resumed run (`append`)."""
        log_path, pid_path = self.log_dir / f"{name}.log", self.log_dir / f"{name}.pid"
        with open(log_path, "ab" if restarts or self.append else "wb") as log_file:
            if restarts or self.append:
                what = f"restart {restarts}" if restarts else "resumed run: start"
                log_file.write(f"--- falconet launcher: {what} of {name}{note} ---\n".encode())
                log_file.flush()
            popen = subprocess.Popen(
                [*(prefix or []), sys.executable, "-m", module, *args, "--exit-with-parent", str(os.getpid())],
                stdin=subprocess.DEVNULL,
                stdout=log_file,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                close_fds=True,
            )
        pid_path.write_text(f"{popen.pid}\n")
        child = Child(name, role, popen, log_path, module, list(args), restarts, list(prefix or []))
        self.children = [c for c in self.children if c.name != name] + [child]

        def wait() -> None:
            popen.wait()
            try:  # the pid file names running processes only (a restart writes its own)
                if pid_path.read_text().strip() == str(popen.pid):
                    pid_path.unlink()
            except OSError:
                pass
            child.exited.set()
            self.events.put(("exit", child))

        threading.Thread(target=wait, name=f"wait-{name}", daemon=True).start()
        return child

    def current(self, name: str) -> Child | None:
        """The latest incarnation of the child `name`."""
        return next((c for c in self.children if c.name == name), None)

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
        for c in children:  # a child's own children (none expected) go with its process group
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


class Supervisor:
    """The restart policy of a ProcessGroup (docs/failures.md, "Supervision"): `on_exit` decides, `start_due` restarts.

    Args:
        group: the children.
        max_restarts: restarts allowed per child (>= 0).
        backoff: seconds before a child's first restart; doubled for each further one (> 0).
    """

    def __init__(self, group: ProcessGroup, max_restarts: int = 3, backoff: float = 0.5) -> None:
        if max_restarts < 0 or backoff <= 0:
            raise ValueError(f"max_restarts must be >= 0 and restart_backoff > 0, got {max_restarts} and {backoff}")
        self.group, self.max_restarts, self.backoff = group, int(max_restarts), float(backoff)
        self._due: dict[str, tuple[float, Child]] = {}  # name -> (monotonic time of the restart, exited child)

    def on_exit(self, child: Child) -> str | None:
        """A child exited: None when it is done (status 0) or an older incarnation, "" when its restart is
        scheduled, else why it is not restarted (the run fails)."""
        if child is not self.group.current(child.name):
            return None
        code = child.popen.returncode
        if code == 0:
            return None
        what = f"{child.name} (pid {child.pid}) exited with status {_status(code)}"
        if code in NO_RESTART:
            return f"{what}; not restarted ({NO_RESTART[code]})"
        if child.restarts >= self.max_restarts:
            return f"{what}; not restarted: it was restarted {child.restarts} time(s) already, the limit"
        delay = self.backoff * 2**child.restarts
        self._due[child.name] = (time.monotonic() + delay, child)
        log.warning(
            "%s; restart %d of %d in %g s (log %s):\n%s",
            what,
            child.restarts + 1,
            self.max_restarts,
            delay,
            child.log_path,
            child.tail(),
        )
        return ""

    def timeout(self) -> float | None:
        """Seconds until the next scheduled restart (None: none scheduled)."""
        if not self._due:
            return None
        return max(0.0, min(t for t, _ in self._due.values()) - time.monotonic())

    def start_due(self) -> list[Child]:
        """Start the restarts whose time has come; returns the new incarnations."""
        now, started = time.monotonic(), []
        for name, (when, old) in list(self._due.items()):
            if when <= now:
                del self._due[name]
                note = f" (previous exit status {_status(old.popen.returncode)})"
                started.append(
                    self.group.spawn(
                        name, old.role, old.module, restart_args(old.role, old.args), old.restarts + 1, note, old.prefix
                    )
                )
        return started

    def pending(self) -> list[str]:
        """Names of children whose restart is scheduled and not yet started."""
        return sorted(self._due)

    def restarts(self) -> dict[str, int]:
        """Restarts so far per child name."""
        return {c.name: c.restarts for c in self.group.children}


def _status(code: int) -> str:
    """An exit status, with the signal's name when a signal ended the process (-9 (SIGKILL))."""
    return f"{code} ({signal.Signals(-code).name})" if code < 0 and -code in signal.valid_signals() else str(code)


def restart_args(role: str, args: list[str]) -> list[str]:
    """A restarted child's arguments: a store keeps its state (no --fresh), a world resumes (--resume)."""
    if role == "store":
        return [a for a in args if a != "--fresh"]
    if role == "world" and "--resume" not in args:
        return [*args, "--resume"]
    return list(args)


def _signal(child: Child, sig: int, group: bool = False, quiet: bool = False) -> None:
    try:
        if group:
            os.killpg(child.pid, sig)  # start_new_session: the child's pid is its process group id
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

    connect: list[str] = field(default_factory=list)  # join this router instead of embedding one
    listen: list[str] = field(default_factory=list)  # endpoints of the embedded router (default: free port)
    zenoh_config: str | None = None
    secure: SecureSetup | None = None  # per-role credentials and ACL (launch.secure)
    run: str | None = None  # base run name (default falconet-<random>)
    remote_agents: list[str] = field(default_factory=list)
    connect_timeout: float = DEFAULTS.connect_timeout  # every process keeps trying to reach the router this long
    join_timeout: float = DEFAULTS.join_timeout
    action_timeout: float = DEFAULTS.action_timeout
    log_level: str = "INFO"  # of the children (their logs are files)
    max_restarts: int = DEFAULTS.max_restarts  # per child (Supervisor)
    restart_backoff: float = DEFAULTS.restart_backoff  # seconds before a first restart, doubled for each further one
    rejoin_timeout: float = DEFAULTS.supervised_rejoin_timeout  # the world waits this long for what left
    store_wait: float = DEFAULTS.supervised_store_wait  # an agent waits this long for the store to come back
    resume: bool = False  # continue the run in config.out (run: from resume_run)
    # "replica": agents predict on replicas of their fields; "central": the store predicts for them
    policy: str = DEFAULTS.policy
    max_lag: int = DEFAULTS.max_lag  # replica: own learns an agent may predict without (docs/distributed.md)
    # of store, world and agents: peer or client (child_transport); default $FALCONET_TRANSPORT, else peer for
    # replica runs and client for central ones (over peers a central agent's last learns of a trial may reach
    # the store after the world reads the trial's node counts; a replica agent waits until its learns are in)
    transport: str | None = None
    # the local agents spread round-robin over this many network namespaces (launch.hosts, docs/hosts.md);
    # 1: every process on this host, no namespaces
    hosts: int = 1

    def __post_init__(self) -> None:
        self.run = check_name("--run", self.run or f"falconet-{secrets.token_hex(3)}")
        if isinstance(self.hosts, bool) or not isinstance(self.hosts, int) or not 1 <= self.hosts <= MAX_HOSTS:
            raise ValueError(f"--hosts must be an integer from 1 to {MAX_HOSTS}, got {self.hosts!r}")
        if self.hosts > 1 and self.connect:
            raise ValueError(
                "--hosts K > 1 runs its own router, listening on the namespaces' veths; leave out --connect"
            )
        if self.transport is None:
            self.transport = default_transport("peer" if self.policy == "replica" else "client")
        if self.transport not in TRANSPORTS:
            raise ValueError(f"--transport must be one of {', '.join(TRANSPORTS)}, got {self.transport!r}")
        if self.policy not in POLICIES:
            raise ValueError(f"--policy must be one of {', '.join(POLICIES)}, got {self.policy!r}")
        if isinstance(self.max_lag, bool) or not isinstance(self.max_lag, int) or self.max_lag < 0:
            raise ValueError(f"--max-lag must be an integer >= 0, got {self.max_lag!r}")
        if isinstance(self.max_restarts, bool) or not isinstance(self.max_restarts, int) or self.max_restarts < 0:
            raise ValueError(f"--max-restarts must be an integer >= 0, got {self.max_restarts!r}")
        for flag, value, positive in (
            ("--restart-backoff", self.restart_backoff, True),
            ("--rejoin-timeout", self.rejoin_timeout, False),
            ("--store-wait", self.store_wait, False),
        ):
            if not math.isfinite(value) or value < 0 or (positive and value == 0):
                raise ValueError(
                    f"{flag} must be a finite number of seconds {'> 0' if positive else '>= 0'}, got {value!r}"
                )

    def config_args(self, role: str, agent: str | None = None) -> list[str]:
        """The `--zenoh-config FILE` of a child: its own identity when secured, else the common file."""
        path = self.secure.config_path(role, agent) if self.secure else self.zenoh_config
        return ["--zenoh-config", path] if path else []

    def config_file(self, role: str) -> str | None:
        """The Zenoh config of the launcher's own session or of the embedded router."""
        return self.secure.config_path(role) if self.secure else self.zenoh_config


def child_transport(options: DistributedOptions, endpoints: list[str]) -> str:
    """The transport of the store, world and agents (docs/distributed.md, "Transport"): options.transport,
    except client for a secured run (direct peer links would bypass the router's access control) and for
    remote agents reached through a router on a loopback endpoint (the children would listen where no other
    host reaches them, and peers that cannot link exchange nothing)."""
    if options.transport == "client":
        return "client"
    if options.secure is not None:
        log.info("secured run: store, world and agents use client transport (docs/secure.md)")
        return "client"
    if options.remote_agents and all(is_loopback(ep) for ep in endpoints):
        log.warning(
            "remote agents and a router reached on %s: store, world and agents use client transport "
            "(connect to the router's routable address for peer links)",
            ", ".join(endpoints),
        )
        return "client"
    assert options.transport is not None  # __post_init__ resolved it
    return options.transport


def run_distributed(
    config: RunConfig,
    options: DistributedOptions | None = None,
    stream=sys.stderr,
    live: Callable[[zenoh.Session, str], Callable[[], None]] | None = None,
) -> tuple[list[SeedResult], list[dict]]:
    """Every seed of `config` over the bus, one after another; returns (results, the world's run summaries).

    `live(session, run)`, when given, is called as each seed's run starts, with this process's session and the
    seed's run name, and returns what to call when it ends (launch.live: a subscriber that only reads)."""
    options = options or DistributedOptions()
    world_options = getattr(config, "world_options", config.domain_options)
    agents = check_wire(config, world_options)
    unknown = sorted(set(options.remote_agents) - set(agents))
    if unknown:
        raise ValueError(
            f"--remote-agents names agents the domain does not have: {', '.join(unknown)} (agents: {', '.join(agents)})"
        )
    out = Path(config.out)
    if not options.resume:
        start_run(config, options.run)
    if len(options.remote_agents) < len(agents):  # local agents load the ahead-of-time kernels: build them once
        _, reason = aot.ensure_built()
        if reason:
            log.warning("agents run their kernels on numba JIT: %s", reason)
    # SIGINT too, explicitly: a launcher started in the background by a shell inherits SIGINT ignored, and
    # Ctrl-C (or `kill -INT`) must still stop it so that --resume can continue, as in the in-process runner.
    previous = {sig: signal.signal(sig, _raise_interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    router: Router | None = None
    hosts = Hosts(options.hosts)
    placed: dict[str, tuple[Host, list[str]]] = {}  # local agent -> its host and the router endpoint there
    try:
        if options.hosts > 1:
            try:
                hosts.open()
            except HostsError as exc:
                raise RunFailed(str(exc)) from None
            local = [a for a in agents if a not in options.remote_agents]
            router, endpoints, placed = _hosts_router(hosts, local, options.config_file("router"))
            session = router.session
            assert session is not None  # an open router has its session
        elif options.connect:
            configure_runtime()  # the launcher's own session: callbacks that only enqueue
            session = zenoh.open(
                make_config("client", options.connect, [], options.config_file("launcher"), options.connect_timeout)
            )
            endpoints = list(options.connect)
        else:
            router = (
                Router(options.listen, config_file=options.config_file("router")).open()
                if options.listen
                else local_router(config_file=options.config_file("router"))
            )
            assert router.session is not None  # an open router has its session
            session, endpoints = router.session, [router.endpoint]
            log.info("router listening on %s", ", ".join(router.listen))
        try:
            results, summaries = [], []
            for seed in config.seed_list:
                result, summary = _run_seed(
                    session, endpoints, config, world_options, agents, seed, options, out, stream, live, placed
                )
                results.append(result)
                summaries.append(summary)
            return results, summaries
        finally:
            if router is None:
                session.close()
    finally:
        if router is not None:
            router.close()
        hosts.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _hosts_router(
    hosts: Hosts, agents: list[str], config_file: str | None
) -> tuple[Router, list[str], dict[str, tuple[Host, list[str]]]]:
    """The embedded router of a run over `hosts`: one port on loopback and on every veth's host end; returns
    it, the endpoint of store and world (the first host end: peers listen on the address they reach the router
    from, and every namespace routes to it) and each agent's host and router endpoint (round-robin)."""
    for attempt in range(5):
        port = free_port()
        listen = [f"tcp/127.0.0.1:{port}", *(f"tcp/{h.host_ip}:{port}" for h in hosts.hosts)]
        try:
            router = Router(listen, config_file=config_file).open()
            break
        except Exception:  # the port was taken meanwhile
            if attempt == 4:
                raise
    log.info("router listening on %s", ", ".join(listen))
    placed = {agent: (host, [f"tcp/{host.host_ip}:{port}"]) for agent, host in hosts.assign(agents).items()}
    return router, [f"tcp/{hosts.hosts[0].host_ip}:{port}"], placed


def resume_run(config: RunConfig, run: str | None = None) -> str:
    """`--resume config.out` of a distributed run (docs/failures.md, "Resume"): the base run name in its run.json,
    after refusing (ValueError, CheckpointError) a contradicting command, a `run` (--run) other than the
    recorded one, or a seed with more complete rows than --trials; records the (possibly longer) --trials in run.json."""
    saved = read_run(config)
    base = saved.get("run")
    if not isinstance(base, str):
        raise ValueError(f"--resume {config.out}: its run.json names no distributed run (no 'run' entry)")
    if run is not None and run != base:
        raise ValueError(f"--resume {config.out}: --run is {run!r} here, {base!r} in the run (leave --run out)")
    for seed in config.seed_list:
        path = rows_path(Path(config.out), f"{base}-s{seed}")
        played = len(_read_rows(path, seed)[0]) if path.exists() else 0
        if played > config.trials:
            raise ValueError(
                f"--resume {config.out}: seed {seed} has already played {played} trials ({path}), "
                f"more than --trials {config.trials}"
            )
    write_run(config, base)
    return base


def rows_path(out: Path, run: str) -> Path:
    """The world's rows file of run `run` (one seed's) in the output directory `out`."""
    return out / "logs" / run / "rows.jsonl"


def check_wire(config: RunConfig, world_options: dict) -> list[str]:
    """The domain's agents; ValueError, naming the problem, unless the run fits the wire's limits (the world's
    own check, world_server.server: state size and action count; trial numbers up to MAX_NUMBER, seeds up to
    MAX_SEED). Called before anything starts, so a run the world would refuse (exit 2) fails at once."""
    env = make(config.domain, **world_options)
    agents = list(env.possible_agents)
    try:
        check_wire_limits(env)  # closes env
    except ValueError as exc:
        raise ValueError(f"domain {config.domain} with options {world_options} cannot run distributed: {exc}") from None
    if config.trials > MAX_NUMBER:
        raise ValueError(
            f"--trials must be at most {MAX_NUMBER} in distributed mode (the wire's trial numbers), got {config.trials}"
        )
    last_seed = config.seed_list[-1]
    if last_seed > MAX_SEED:
        raise ValueError(
            f"--first-seed + --seeds - 1 must be at most {MAX_SEED} in distributed mode (the wire's "
            f"seeds), got {last_seed}"
        )
    return agents


def _raise_interrupt(signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _run_seed(
    session: zenoh.Session,
    endpoints: list[str],
    config: RunConfig,
    world_options: dict,
    agents: list[str],
    seed: int,
    options: DistributedOptions,
    out: Path,
    stream,
    live: Callable[[zenoh.Session, str], Callable[[], None]] | None = None,
    placed: dict[str, tuple[Host, list[str]]] | None = None,
) -> tuple[SeedResult, dict]:
    placed = placed or {}
    run = f"{options.run}-s{seed}"
    keys = Keys(run)
    log_dir, rows = out / "logs" / run, rows_path(out, run)
    played = _read_rows(rows, seed) if options.resume and rows.exists() else ([], [])
    done = played[0]  # the trials played before this launch
    if len(done) == config.trials:
        log.info("run %s: all %d trials are in %s already", run, config.trials, rows)
        return _seed_result(run, seed, played, agents, options, [], {}, 0, {}, len(done))
    events: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
    subs = [
        session.declare_subscriber(keys.trials, callback(lambda s: events.put(("row", payload_bytes(s.payload))))),
        session.declare_subscriber(keys.control, callback(lambda s: events.put(("control", payload_bytes(s.payload))))),
    ]
    detach_live = live(session, run) if live is not None else None
    group = ProcessGroup(log_dir, events, append=bool(done))
    transport = child_transport(options, endpoints)
    base = ["--run", run, "--log-level", options.log_level, "--connect-timeout", str(options.connect_timeout)]
    base += ["--transport", transport]
    common = [*base, *_connect_args(endpoints)]
    progress = Progress(f"{config.domain} seed {seed} (distributed)", config.trials, stream=stream)
    progress.recent = [r.success for r in done[-WINDOW:]]  # the moving success continues across a resume
    bus_rows: list[TrialRecord] = []
    summary: dict = {}
    invalid = InvalidMessages(log)  # trial rows and control messages this launcher rejected
    supervisor = Supervisor(group, options.max_restarts, options.restart_backoff)
    try:
        group.spawn(
            "store",
            "store",
            "policy_store",
            [
                *common,
                *options.config_args("store"),
                "--agents",
                ",".join(agents),
                "--sharing",
                config.sharing,
                "--params",
                json.dumps(config.params.to_dict()),
                "--snapshot-dir",
                str(out / "snapshots" / run),
                "--policy",
                options.policy,
                *([] if done else ["--fresh"]),
            ],
        )
        for agent in agents:
            if agent not in options.remote_agents:
                host, host_endpoints = placed.get(agent, (None, endpoints))
                group.spawn(
                    f"agent-{agent}",
                    "agent",
                    "agent_node",
                    [
                        *base,
                        *_connect_args(host_endpoints),
                        *options.config_args("agent", agent),
                        "--id",
                        agent,
                        "--join-timeout",
                        str(options.join_timeout),
                        "--store-wait",
                        str(options.store_wait),
                        "--policy",
                        options.policy,
                        "--max-lag",
                        str(options.max_lag),
                        *(
                            ["--stats-file", str(_stats_path(log_dir, agent, bool(done)))]
                            if options.policy == "replica"
                            else []
                        ),
                    ],
                    prefix=host.exec_prefix() if host else None,
                )
        if options.remote_agents:
            print(
                f"waiting for remote agents {', '.join(options.remote_agents)} of run {run!r}: start each "
                f"with `falconet agent --connect <router> --run {run} --id ID --transport {transport}"
                f"{' --zenoh-config ' + str(options.secure.directory / 'agent-ID.json5') if options.secure else ''}`",
                file=stream,
                flush=True,
            )
        world = group.spawn(
            "world",
            "world",
            "world_server",
            [
                *common,
                *options.config_args("world"),
                "--domain",
                config.domain,
                "--options",
                json.dumps(world_options),
                "--seed",
                str(seed),
                "--trials",
                str(config.trials),
                "--rows",
                str(rows),
                "--join-timeout",
                str(options.join_timeout),
                "--action-timeout",
                str(options.action_timeout),
                "--rejoin-timeout",
                str(options.rejoin_timeout),
                *(["--resume"] if done else []),
            ],
        )
        log.info(
            "run %s: store, world and %d agent process(es) started%s; logs in %s",
            run,
            len(group.of_role("agent")),
            f", resuming after trial {len(done)}" if done else "",
            log_dir,
        )
        world_over, world_failed = False, ""  # the world exited 0, or for good (why)
        item: Any  # a row's or control message's bytes, or the Child that exited
        while not (world_over and events.empty()):
            try:
                kind, item = events.get(timeout=supervisor.timeout())
            except queue.Empty:
                kind, item = "due", None
            supervisor.start_due()
            if kind == "row":
                try:
                    rec = TrialRecord.decode(item, keys.trials)
                except WireError as exc:
                    invalid.record("trial row", keys.trials, exc)
                    continue
                bus_rows.append(rec)
                progress.update(_trial_row(rec))
            elif kind == "control":
                try:
                    msg = Control.decode(item, keys.control)
                except WireError as exc:
                    invalid.record("control message", keys.control, exc)
                    continue
                summary = msg.summary
                if msg.command == "abort":
                    summary = {**summary, "abort": msg.reason}
            elif kind == "exit":
                child: Child = item
                why = supervisor.on_exit(child)
                if child.role == "world" and child is group.current("world") and why != "":
                    world, world_over, world_failed = child, True, why or ""
                elif why:
                    raise RunFailed(_failure(child, why))
        progress.close()
        if world_failed:
            reason = summary.get("abort")
            raise RunFailed(
                _failure(world, f"the world server failed: {reason + '; ' if reason else ''}{world_failed}")
            )
        pending = supervisor.pending()  # crashed near the end: no restart needed any more
        if pending:
            log.warning("the world has finished; %s not restarted", ", ".join(pending))
        # the world published 'done': the agents exit by themselves, then the store is stopped
        late = group.wait_exit(group.of_role("agent"), timeout=15.0)
        if late:
            log.warning("agents still running after the world finished: %s", ", ".join(c.name for c in late))
        group.stop_all()
        bad = [c for c in group.children if c.popen.returncode != 0 and c.name not in pending]
        if bad:
            raise RunFailed("; ".join(_failure(c, f"{c.name} exited with status {c.popen.returncode}") for c in bad))
    finally:
        group.stop_all()
        for sub in subs:
            sub.undeclare()
        if detach_live is not None:
            detach_live()
    records = _read_rows(rows, seed) if rows.exists() else (bus_rows, [])
    if len(records[0]) != config.trials:
        raise RunFailed(f"run {run}: the world reported {len(records[0])} of {config.trials} trials")
    if options.policy == "replica":
        summary = {**summary, "replica": _replica_figures(log_dir, agents, options)}
    if placed:
        summary = {**summary, "hosts": _hosts_record(placed)}
    return _seed_result(
        run, seed, records, agents, options, bus_rows, summary, invalid.count, supervisor.restarts(), len(done)
    )


def _connect_args(endpoints: list[str]) -> list[str]:
    return [arg for ep in endpoints for arg in ("--connect", ep)]


def _hosts_record(placed: dict[str, tuple[Host, list[str]]]) -> dict:
    """distributed.json's `hosts`: every namespace with its veth and addresses, and each agent's namespace."""
    hosts = sorted({host for host, _ in placed.values()}, key=lambda h: h.index)
    return {
        "namespaces": [h.to_dict() for h in hosts],
        "agents": {agent: host.ns for agent, (host, _) in placed.items()},
    }


def _stats_path(log_dir: Path, agent: str, resumed: bool) -> Path:
    """Where an agent process appends its replica figures (a fresh launch starts the file anew)."""
    path = log_dir / f"agent-{agent}.replica.jsonl"
    if not resumed:
        path.unlink(missing_ok=True)
    return path


def _replica_figures(log_dir: Path, agents: list[str], options: DistributedOptions) -> dict:
    """Per local agent: its processes' replica figures (policy_store.replica.replica_figures)."""
    figures = {}
    for agent in agents:
        if agent in options.remote_agents:
            continue
        path = log_dir / f"agent-{agent}.replica.jsonl"
        reports = []
        if path.exists():
            for line in path.read_text().splitlines():
                try:
                    reports.append(json.loads(line))
                except json.JSONDecodeError:
                    log.warning("%s: a line that is not JSON skipped", path)
        figures[agent] = replica_figures(reports)
    return figures


def _seed_result(
    run: str,
    seed: int,
    played: tuple[list[TrialRecord], list[dict]],
    agents: list[str],
    options: DistributedOptions,
    bus_rows: list[TrialRecord],
    summary: dict,
    invalid: int,
    restarts: dict[str, int],
    resumed: int,
) -> tuple[SeedResult, dict]:
    """A seed's SeedResult and summary from its (>= 1) trial records and void events (`played`: its rows file's),
    the rows that came over the bus, the world's summary, this launcher's invalid-message count and the restarts;
    `resumed`: the trials played before this launch."""
    records, voids = played
    if len(bus_rows) != len(records) - resumed:
        log.warning("run %s: %d of %d trial rows came over the bus", run, len(bus_rows), len(records) - resumed)
    # the world's summary has its own, the store's and the agents' counts (world_server.server); this one's too
    counts = {**summary.get("invalid_messages", {}), "launcher": invalid}
    faults = {
        "voided_trials": len(voids),
        "voids": voids,
        "agent_restarts": {a: restarts.get(f"agent-{a}", 0) for a in agents if a not in options.remote_agents},
        "store_restarts": restarts.get("store", 0),
        "world_restarts": restarts.get("world", 0),
        "missing_actions": sum(r.missing for r in records),
    }
    result = SeedResult(
        seed,
        [_trial_row(r) for r in records],
        dict(records[-1].field_nodes),
        sum(r.steps for r in records),
        sum(r.decisions for r in records),
        records[-1].wall_s,
        counts,
        faults=faults,
    )
    return result, {
        "run": run,
        "seed": seed,
        "policy": options.policy,
        **({"max_lag": options.max_lag} if options.policy == "replica" else {}),
        **summary,
        "invalid_messages": counts,
        "faults": faults,
        **({"resumed_after_trial": resumed} if resumed else {}),
    }


def _trial_row(rec: TrialRecord) -> TrialsCsvRow:
    return TrialsCsvRow(rec.seed, rec.trial, rec.success, rec.steps, rec.nodes, rec.epsilon, rec.wall_s)


def _read_rows(path: Path, seed: int) -> tuple[list[TrialRecord], list[dict]]:
    """The world's rows file: its trial records and the void events written with them (world_server.server);
    only complete lines count (a partial last line, of a crash, does not); ValueError naming the line unless
    they are trials 1..k of `seed`."""
    records: list[TrialRecord] = []
    voids: list[dict] = []
    data = path.read_bytes()
    for n, line in enumerate(data[: data.rfind(b"\n") + 1].decode().splitlines(), 1):
        if line.strip():
            row = json.loads(line)
            rec = TrialRecord.from_dict(row, f"{path}:{n}")
            if (rec.seed, rec.trial) != (seed, len(records) + 1):
                raise ValueError(
                    f"{path}:{n}: a row of seed {rec.seed} trial {rec.trial}, expected seed {seed} "
                    f"trial {len(records) + 1}: not this run's rows"
                )
            records.append(rec)
            voids.extend(row.get("voided", []))
    return records, voids


def _failure(child: Child, what: str) -> str:
    tail = child.tail()
    return f"{what} (log {child.log_path})" + (f":\n{tail}" if tail else "")


__all__ = [
    "run_distributed",
    "resume_run",
    "rows_path",
    "check_wire",
    "DistributedOptions",
    "ProcessGroup",
    "Supervisor",
    "RunFailed",
    "STOP_ORDER",
    "NO_RESTART",
    "restart_args",
    "child_transport",
]
