"""The live view on the command line: `falconet run ... --live [HOST:]PORT` and `falconet watch`.

The server thread is a daemon: it lives as long as the command, and the page says "disconnected" once the
command has ended.
"""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Callable
from typing import Any

from launch.config import SENSINGS, RunConfig, parse_option
from launch.live.hub import LiveHub, parse_address
from launch.live.server import LiveServer

LIVE_HELP = (
    "serve a live view of the run on [HOST:]PORT (host 127.0.0.1 unless given; 0: a free port; the URL is "
    "printed at start; docs/live.md)"
)


def add_live_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--live", default=None, metavar="[HOST:]PORT", help=LIVE_HELP)


def start_live(
    address: str, config: dict[str, Any], domain: str, total: int | None, secure: bool = False, stream=sys.stderr
) -> tuple[LiveHub, LiveServer]:
    """A hub and its server on `address` ([HOST:]PORT); prints the URL on `stream`."""
    host, port = parse_address(address)
    hub = LiveHub(config, domain, total)
    server = LiveServer(hub, host, port, secure=secure)
    print(f"falconet: live view at {server.url}", file=stream, flush=True)
    return hub, server


def live_for_run(args: argparse.Namespace, config: RunConfig) -> LiveHub | None:
    """The hub of `falconet run --live` (None without --live). In-process the runner is the one process."""
    if getattr(args, "live", None) is None:
        return None
    secure = bool(getattr(args, "secure", False) or getattr(args, "secure_dir", None))
    shown = config.info()
    hub, _ = start_live(args.live, shown, config.domain, config.trials, secure)
    if config.mode == "inprocess":
        hub.health({"runner (in-process)": {"alive": True, "restarts": 0, "invalid": None}})
        if config.workers > 1:
            print("falconet: note: with --live, seeds run one after another in this process", file=sys.stderr)
    return hub


def bus_feed(hub: LiveHub | None, config: RunConfig) -> Callable[[Any, str], Callable[[], None]] | None:
    """For launch.distributed: attach a BusWatcher to each seed's run on the launcher's session."""
    if hub is None:
        return None
    from launch.live.bus import BusWatcher

    def attach(session: Any, run: str) -> Callable[[], None]:
        hub.update_config(run=run)
        return BusWatcher(session, run, hub, config.domain, config.world_options).close

    return attach


def watch_main(argv: list[str]) -> int:
    """`falconet watch`: attach a live view to a distributed run that is already going."""
    from launch.live.bus import BusWatcher
    from wire.session import configure_runtime, make_config, open_session

    p = argparse.ArgumentParser(
        prog="falconet watch",
        description="Serve a live view of a distributed run that is already going (it only subscribes).",
    )
    p.add_argument("--connect", action="append", required=True, metavar="ENDPOINT", help="the run's router")
    p.add_argument("--run", required=True, metavar="NAME", help="the run name given to `falconet run --run`")
    p.add_argument("--seed", type=int, default=0, help="which seed's run NAME-s<seed> to watch (default 0)")
    p.add_argument("--live", default="0", metavar="[HOST:]PORT", help=LIVE_HELP + " (default 0)")
    p.add_argument("--secure", action="store_true", help="require a token in the URL also on loopback")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="Zenoh JSON5 config of this session")
    p.add_argument("--domain", default=None, help="the run's domain (default: guessed from its agents' ids)")
    p.add_argument(
        "--sensing", "--team", choices=SENSINGS, default=None, help="herding: the run's sensing (the board's agents)"
    )
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="the run's domain options")
    p.add_argument("--for", dest="seconds", type=float, default=None, help="stop after this many seconds")
    args = p.parse_args(argv)
    from wire.cli import Exit

    try:
        if args.option and args.domain is None:
            raise ValueError("--option needs --domain (options are parsed as the domain's types)")
        options = dict(parse_option(args.domain, o) for o in args.option) if args.domain else {}
        if args.domain is not None:  # validates the domain and its options, adds the sensing where it has one
            options = RunConfig(args.domain, domain_options=options, sensing=args.sensing or "nam").world_options
        run = f"{args.run}-s{args.seed}"
        configure_runtime()
        session = open_session(make_config("client", args.connect, [], args.zenoh_config, 10.0))
    except (ValueError, ConnectionError) as exc:
        print(f"falconet watch: error: {exc}", file=sys.stderr)
        return Exit.USAGE
    hub = LiveHub(
        {"run": run, "connect": args.connect, "domain": args.domain, "domain_options": options}, args.domain or "", None
    )
    watcher = BusWatcher(session, run, hub, args.domain, options)  # subscribed before the URL is printed
    try:
        host, port = parse_address(args.live)
        server = LiveServer(hub, host, port, secure=args.secure)
    except ValueError as exc:
        watcher.close()
        session.close()
        print(f"falconet watch: error: {exc}", file=sys.stderr)
        return Exit.USAGE
    print(f"falconet watch: live view of run {run} at {server.url}", file=sys.stderr, flush=True)
    try:
        threading.Event().wait(args.seconds)
    except KeyboardInterrupt:
        pass
    finally:
        watcher.close()
        server.close()
        session.close()
    return 0
