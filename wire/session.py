"""Opening Zenoh sessions from command-line flags, and the callback wrapper every process uses.

Every falconet process takes the same flags (add_zenoh_args): ``--connect ENDPOINT`` and ``--listen ENDPOINT``
(repeatable), ``--zenoh-config FILE`` (a Zenoh JSON5 config passed through: auth, TLS, ACL, lease, ...),
``--connect-timeout S``, ``--run NAME`` and, for store, world and agents, ``--transport peer|client``. The
config file is the base; falconet then sets the mode (``peer`` or ``client`` for store, world and agents,
``router`` for the router), turns multicast scouting off (a stray router on the host must not join a run),
turns gossip scouting on for routers and peers only (peers learn each other's endpoints from the router and
link directly; clients send everything through the router), raises the link's queue of data batches to at
least TX_QUEUE_BATCHES (see configure_runtime), sets Zenoh's shared memory and its threshold (SHARED_MEMORY,
SHARED_MEMORY_THRESHOLD), and sets the endpoints given on the command line; a peer without ``--listen`` listens on a free port of the address its
host routes the router's address from (peer_listen). docs/distributed.md, "Transport", says which to use when.
"""

from __future__ import annotations

import argparse
import atexit
import json
import logging
import os
import socket
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

log = logging.getLogger("falconet.wire")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

# Zenoh's runtime threads (the ZENOH_RUNTIME environment variable, read when a process opens its first
# session). Zenoh's default is five tokio runtimes of up to two threads each (rx, tx, app, net, acc): a message
# then crosses several threads in every process, and each thread wake-up can cost more than the Python work of
# a step. Store, world and agents run "single", all of Zenoh on one thread: a direct callback runs in the
# thread that read the message, and what it sends is written when it returns (docs/performance.md has the step
# times of both). The price: a callback must never block on Zenoh, since the thread that would unblock it is
# the one it occupies; falconet's callbacks only enqueue, or (agent, store) send at most a few small
# non-express messages, which fit in the link's queue.
# Routers run "single" too. The profile "router" ($FALCONET_ZENOH_RUNTIME=router) adds a thread that writes
# the links: a router forwards with the sender's congestion control, and a BLOCK message for a link whose queue
# is full (16 batches of 64 KB: a MiB payload without shared memory fills it) waits until the queue drains; on
# one thread the waiting thread is the one that drains it, so the router stops for Zenoh's 5 s and closes the
# link (docs/performance.md, "Scaling the team": why shared memory stays on until routers run "router").
RUNTIME_PROFILES = {
    "single": "(rx: (handover: app), tx: (handover: app), net: (handover: app), acc: (handover: app), "
    "app: (worker_threads: 1))",
    "router": "(rx: (handover: app), tx: (worker_threads: 1), net: (handover: app), acc: (handover: app), "
    "app: (worker_threads: 1))",
}
_RUNTIME_MARK = "FALCONET_ZENOH_RUNTIME_SET"  # the ZENOH_RUNTIME value falconet set (a child may redo it)
# With one thread, what a callback sends waits in the link's queue until the callback returns; Zenoh's default
# queue holds 2 batches of up to 64 KB for data, and an express message closes its batch, so a callback with
# three express puts blocks (until Zenoh's 5 s congestion timeout). falconet's callbacks send no express
# messages, and the queue is raised to this many batches (Zenoh's maximum) as a margin.
TX_QUEUE_BATCHES = 16
# Zenoh's shared memory (transport/shared_memory), on: Zenoh copies every message above the threshold below
# (a snapshot, a MiB payload) into a 16 MB pool on the host, which each receiving process maps; a process that
# receives such messages all the time touches the whole pool as its ring turns (16-20 MB of resident memory).
# Off, MiB messages fill the routers' link queues, which a router on one thread does not survive (see
# RUNTIME_PROFILES).
SHARED_MEMORY = True
# The size above which a message goes through that pool (Zenoh's default: 3 KB). Above every step message (a
# 32-shepherd delta is 5-8 KB) and below the MiB ones that need the pool: an agent maps the pool but touches only
# what its snapshots use (docs/performance.md, "Agent memory").
SHARED_MEMORY_THRESHOLD = 64 * 1024


def configure_runtime() -> str | None:
    """Choose Zenoh's runtime threads for this process before its first session opens (see above).

    $FALCONET_ZENOH_RUNTIME overrides the default "single": a profile name ("single", "router"), "zenoh"
    (Zenoh's own default threads), or a ZENOH_RUNTIME value. A ZENOH_RUNTIME set by the user (not inherited from a falconet
    parent) is left alone. Returns the ZENOH_RUNTIME value in effect (None: Zenoh's default). Without effect
    once the process has opened a session.
    """
    current = os.environ.get("ZENOH_RUNTIME")
    if current is not None and current != os.environ.get(_RUNTIME_MARK):
        return current  # the user's
    choice = os.environ.get("FALCONET_ZENOH_RUNTIME", "").strip() or "single"
    if choice == "zenoh":
        os.environ.pop("ZENOH_RUNTIME", None)
        os.environ.pop(_RUNTIME_MARK, None)
        return None
    value = RUNTIME_PROFILES.get(choice, choice)
    os.environ["ZENOH_RUNTIME"] = os.environ[_RUNTIME_MARK] = value
    return value


TRANSPORTS = ("peer", "client")
DEFAULT_TRANSPORT = "client"
"""The transport of store, world and agents unless $FALCONET_TRANSPORT or --transport says otherwise: "peer"
(direct links between them, the router only for discovery and for clients) or "client" (every message through
the router). Client, because over peers the world's node counts after a trial may miss the agents' last
learns of that trial (docs/distributed.md, "Transport")."""
# How peers find each other: the router gossips the endpoints of the peers linked to it, and of each pair of
# peers the one with the greater Zenoh id opens the link (one link per pair, not two).
GOSSIP_AUTOCONNECT = {"router": [], "peer": ["router", "peer"]}
GOSSIP_STRATEGY = {"peer": {"to_router": "always", "to_peer": "greater-zid"}}

CONNECT_TIMEOUT = 10.0  # seconds a process keeps trying to reach the router at start (wire.cli.DEFAULTS)


def add_zenoh_args(
    parser: argparse.ArgumentParser,
    run_required: bool = True,
    run_default: str | None = "falconet",
    helps: dict[str, str] | None = None,
    child: bool = True,
    transport: bool = True,
) -> None:
    """The session flags of every falconet program (see the module docstring): `helps` replaces the help of
    a flag (by its dest: connect, listen, zenoh_config, run, log_level, transport) where a program uses it its
    own way; `child` adds the hidden --exit-with-parent of processes the launcher starts; `transport` the
    --transport flag (all but the router)."""
    helps = helps or {}
    g = parser.add_argument_group("session")
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=helps.get(
            "connect",
            f"router endpoint to connect to, e.g. tcp/HOST:7447 (repeatable; default {DEFAULT_ENDPOINT} "
            f"for clients unless --listen or the config file names endpoints)",
        ),
    )
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=helps.get(
            "listen",
            "endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; a peer without it listens on a free port "
            "of the address it reaches the router from)",
        ),
    )
    g.add_argument(
        "--zenoh-config",
        metavar="FILE",
        default=None,
        help=helps.get(
            "zenoh_config", "Zenoh JSON5 configuration used as the base (mode and scouting are set by falconet)"
        ),
    )
    g.add_argument(
        "--connect-timeout",
        type=float,
        default=CONNECT_TIMEOUT,
        metavar="S",
        help=f"seconds to keep trying to reach the router at start (default {CONNECT_TIMEOUT:g})",
    )
    g.add_argument(
        "--run",
        required=run_required,
        default=None if run_required else run_default,
        metavar="NAME",
        help=helps.get("run", "run name: every key is under falconet/<run>/"),
    )
    if transport:
        g.add_argument(
            "--transport",
            choices=TRANSPORTS,
            default=None,
            help=helps.get(
                "transport",
                f"peer: direct links to the other peers of the run, the router for discovery; client: every "
                f"message through the router (default $FALCONET_TRANSPORT or {DEFAULT_TRANSPORT}; client "
                f"with a --zenoh-config that holds user/password credentials)",
            ),
        )
    if child:
        g.add_argument("--exit-with-parent", type=int, default=None, metavar="PID", help=argparse.SUPPRESS)
    g.add_argument(
        "--log-level",
        default=os.environ.get("FALCONET_LOG", "INFO"),
        type=_log_level,
        metavar="LEVEL",
        help=helps.get(
            "log_level", "logging level: DEBUG, INFO, WARNING, ERROR or CRITICAL (default INFO, or $FALCONET_LOG)"
        ),
    )


def _log_level(text: str) -> str:
    level = text.strip().upper()
    if level not in ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"):
        raise argparse.ArgumentTypeError(f"expected DEBUG, INFO, WARNING, ERROR or CRITICAL, got {text!r}")
    return level


def make_config(
    mode: str,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    config_file: str | None = None,
    connect_timeout: float | None = None,
) -> zenoh.Config:
    """A zenoh.Config for one falconet process (see the module docstring for what is set)."""
    if mode not in ("client", "router", "peer"):
        raise ValueError(f"mode must be client, router or peer, got {mode!r}")
    conf = _read_config(config_file)
    connect, listen = list(connect or []), list(listen or [])
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(SHARED_MEMORY))
    conf.insert_json5(
        "transport/shared_memory/transport_optimization/message_size_threshold", str(SHARED_MEMORY_THRESHOLD)
    )
    conf.insert_json5("scouting/gossip/enabled", json.dumps(mode != "client"))
    if mode != "client":
        conf.insert_json5("scouting/gossip/multihop", "false")
        conf.insert_json5("scouting/gossip/autoconnect", json.dumps(GOSSIP_AUTOCONNECT))
        conf.insert_json5("scouting/gossip/autoconnect_strategy", json.dumps(GOSSIP_STRATEGY))
    try:
        batches = int(json.loads(conf.get_json("transport/link/tx/queue/size/data")))
    except Exception:
        batches = 0
    if batches < TX_QUEUE_BATCHES:
        conf.insert_json5("transport/link/tx/queue/size/data", str(TX_QUEUE_BATCHES))
    if mode != "router" and not connect and not (listen and mode == "client") and not _endpoints(conf, "connect"):
        connect = [DEFAULT_ENDPOINT]
    if mode == "peer" and not listen and not _endpoints(conf, "listen"):
        listen = peer_listen(connect or _endpoints(conf, "connect"))
    try:
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        if connect_timeout is not None and mode != "router":
            # like a client, a peer that cannot reach the router within the timeout fails to open
            conf.insert_json5("connect/timeout_ms", str(int(max(0.0, connect_timeout) * 1000)))
            conf.insert_json5("connect/exit_on_failure", "true")
    except Exception as exc:
        raise ValueError(f"bad endpoint in {connect + listen}: {exc}") from None
    return conf


def _read_config(config_file: str | None) -> zenoh.Config:
    if not config_file:
        return zenoh.Config()
    try:
        return zenoh.Config.from_file(config_file)
    except Exception as exc:
        raise ValueError(f"cannot read Zenoh config {config_file}: {exc}") from None


def peer_listen(connect: list[str]) -> list[str]:
    """The listen endpoint of a peer that was given none: a free TCP port on the address this host sends
    from to reach the first router endpoint with an IP address (the source address of that route, found with
    an unconnected UDP socket: no packet is sent). The other peers reach it there whenever they reach the
    router the same way; a router on 127.0.0.1 gives 127.0.0.1. Never the wildcard address, whose gossiped
    endpoints name every interface of the host, unreachable ones too."""
    for endpoint in connect:
        address = _ip_address(endpoint)
        if address is None:
            continue
        host, port = address
        try:
            family, _, _, _, sockaddr = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
            with socket.socket(family, socket.SOCK_DGRAM) as probe:
                probe.connect(sockaddr)
                source = probe.getsockname()[0]
        except OSError as exc:
            log.warning("no route to the router at %s (%s): listening on 127.0.0.1", endpoint, exc)
            continue
        return [f"tcp/[{source}]:0" if ":" in source else f"tcp/{source}:0"]
    return ["tcp/127.0.0.1:0"]


def _ip_address(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a tcp/udp/tls/quic/ws endpoint (metadata and config after ? or # dropped), else None."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in ("tcp", "udp", "tls", "quic", "ws"):
        return None
    host, _, port = rest.split("?", 1)[0].split("#", 1)[0].rpartition(":")
    if not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def default_transport(fallback: str = DEFAULT_TRANSPORT) -> str:
    """$FALCONET_TRANSPORT (peer or client), else `fallback`; ValueError for another value."""
    value = os.environ.get("FALCONET_TRANSPORT", "").strip() or fallback
    if value not in TRANSPORTS:
        raise ValueError(f"$FALCONET_TRANSPORT must be one of {', '.join(TRANSPORTS)}, got {value!r}")
    return value


def resolve_transport(transport: str | None, config_file: str | None = None) -> str:
    """The transport of a store, world or agent: `transport` (--transport) if given, else client when the
    config file holds user/password credentials (a secured run: the router's ACL must see every message),
    else default_transport(). ValueError for peer with such credentials: direct links would bypass the ACL."""
    if transport is not None and transport not in TRANSPORTS:
        raise ValueError(f"--transport must be one of {', '.join(TRANSPORTS)}, got {transport!r}")
    secured = config_file is not None and _has_credentials(_read_config(config_file))
    if secured and transport == "peer":
        raise ValueError(
            f"--transport peer with the credentials of {config_file}: direct peer links bypass the router's "
            f"access control, so a secured process uses --transport client (docs/secure.md)"
        )
    return transport or ("client" if secured else default_transport())


def is_loopback(endpoint: str) -> bool:
    """Whether an endpoint names this host only (127.0.0.0/8, ::1, localhost, or a unix socket)."""
    if endpoint.startswith("unixsock"):
        return True
    address = _ip_address(endpoint)
    if address is None:
        return False
    host = address[0]
    return host in ("localhost", "::1") or host.startswith("127.")


def _has_credentials(conf: zenoh.Config) -> bool:
    try:
        return json.loads(conf.get_json("transport/auth/usrpwd/user")) is not None
    except Exception:
        return False


def _endpoints(conf: zenoh.Config, section: str) -> list[str]:
    """The endpoints a config file sets in a section (Zenoh's own per-mode defaults, a map, do not count)."""
    try:
        value = json.loads(conf.get_json(f"{section}/endpoints"))
    except Exception:
        return []
    return [str(v) for v in value] if isinstance(value, list) else []


def config_from_args(args: argparse.Namespace, mode: str | None = None) -> zenoh.Config:
    """The config of a store, world or agent from its session flags; `mode` defaults to its --transport
    (resolve_transport)."""
    mode = mode or resolve_transport(getattr(args, "transport", None), args.zenoh_config)
    return make_config(mode, args.connect, args.listen, args.zenoh_config, args.connect_timeout)


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """zenoh.open with an error that says where it tried to connect."""
    try:
        return zenoh.open(conf)
    except Exception as exc:
        try:
            where = conf.get_json("connect/endpoints")
        except Exception:
            where = "?"
        raise ConnectionError(f"cannot open a Zenoh session (connect endpoints {where}): {exc}") from None


CALLBACK_CPU_ENV = "FALCONET_CALLBACK_CPU"
"""Set to a directory, every process started with it times the CPU (thread time) of its Zenoh callbacks and
writes {"argv0": sys.argv[0], "callbacks": {qualname: [calls, cpu_s]}} to DIR/<pid>.json at exit; `falconet
bench bus` reads them (the Python share of each process's CPU). Unset: callbacks are not timed."""
_callback_cpu: dict[str, list[float]] = {}


def _write_callback_cpu(directory: str) -> None:
    if not os.path.isdir(directory):  # its reader is done with it (a launcher in the bench's own process)
        return
    try:
        with open(os.path.join(directory, f"{os.getpid()}.json"), "w") as out:
            json.dump({"argv0": sys.argv[0], "callbacks": _callback_cpu}, out)
    except OSError as exc:
        log.warning("cannot write the callback CPU times to %s: %s", directory, exc)


def _timed(fn: Callable[[Any], Any], directory: str) -> Callable[[Any], Any]:
    """fn, adding its calls and their thread CPU time to the process's table (CALLBACK_CPU_ENV)."""
    if not _callback_cpu:
        atexit.register(_write_callback_cpu, directory)
    record = _callback_cpu.setdefault(getattr(fn, "__qualname__", repr(fn)), [0, 0.0])
    clock = time.thread_time

    def timed(arg: Any) -> None:
        start = clock()
        try:
            fn(arg)
        finally:
            record[0] += 1
            record[1] += clock() - start

    return timed


def callback(fn: Callable[[Any], Any]) -> Any:
    """A direct Zenoh callback: runs in Zenoh's network thread, so it must stay short (µs to tens of µs) and
    never block on Zenoh: no blocking get, no express put, no more than a few small puts (configure_runtime).

    Direct callbacks keep the order in which one link delivered messages across all of a session's
    subscribers and queryables. zenoh-python's default (indirect: one Python thread per declared entity)
    loses it: an agent's predict can then reach the store before the learn it put just before, which would
    make a distributed run differ from the in-process one.
    """

    directory = os.environ.get(CALLBACK_CPU_ENV)
    run = _timed(fn, directory) if directory else fn

    def safe(arg: Any) -> None:
        try:
            run(arg)
        except Exception:  # an exception must never unwind into Zenoh's thread
            log.exception("callback %s failed", getattr(fn, "__qualname__", fn))

    return zenoh.handlers.Callback(safe, indirect=False)


def setup_logging(level: str, name: str) -> None:
    logging.basicConfig(
        level=getattr(logging, str(level).upper(), logging.INFO),
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
    )


class StopFlag:
    """Set by SIGTERM/SIGINT (install_signal_handlers) or by the parent going away (watch_parent)."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.reason = ""
        self._listeners: list[Callable[[], None]] = []

    def set(self, reason: str) -> None:
        if not self.event.is_set():
            self.reason = reason
            self.event.set()
            for fn in list(self._listeners):
                try:
                    fn()
                except Exception:
                    log.exception("stop listener failed")

    def on_set(self, fn: Callable[[], None]) -> None:
        self._listeners.append(fn)

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float | None) -> bool:
        return self.event.wait(timeout)


def install_signal_handlers(stop: StopFlag) -> None:
    """SIGTERM and SIGINT set the stop flag (the main loop then leaves its `with zenoh.open` block)."""
    import signal

    def handler(signum: int, _frame: Any) -> None:
        stop.set(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def watch_parent(pid: int | None, stop: StopFlag, every_s: float = 0.5) -> None:
    """When started by the launcher: stop if it disappears (e.g. SIGKILLed), so no process is orphaned.

    This is a watchdog, not synchronisation: a daemon thread checks the parent pid twice a second.
    """
    if not pid:
        return

    def watch() -> None:
        while not stop.wait(every_s):
            if os.getppid() != pid:
                stop.set(f"parent {pid} is gone")
                return

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def run_process(
    body: Callable[[StopFlag], int], parent_pid: int | None, log: logging.Logger, error_status: int = 1
) -> int:
    """The common tail of every process's main: set the Zenoh runtime, install SIGTERM/SIGINT handlers and
    the parent watchdog, then run `body(stop)`; an exception is logged and becomes `error_status`."""
    configure_runtime()
    stop = StopFlag()
    install_signal_handlers(stop)
    watch_parent(parent_pid, stop)
    try:
        return body(stop)
    except Exception as exc:  # e.g. no router to connect to
        log.error("%s", exc)
        return error_status


__all__ = [
    "run_process",
    "add_zenoh_args",
    "make_config",
    "config_from_args",
    "open_session",
    "callback",
    "CALLBACK_CPU_ENV",
    "setup_logging",
    "StopFlag",
    "install_signal_handlers",
    "watch_parent",
    "DEFAULT_ENDPOINT",
    "DEFAULT_TRANSPORT",
    "TRANSPORTS",
    "default_transport",
    "peer_listen",
    "is_loopback",
    "resolve_transport",
    "configure_runtime",
    "RUNTIME_PROFILES",
]
