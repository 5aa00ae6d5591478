"""The router: a Zenoh session in router mode (SPEC §4), embedded by the launcher or run alone.

`falconet router --listen tcp/0.0.0.0:7447` runs one until SIGINT/SIGTERM and logs the falconet processes
that come and go (their liveliness tokens). `zenohd` with the same JSON5 config is the production alternative.
"""

from __future__ import annotations

import argparse
import logging
import socket
import sys

import zenoh

from wire import (
    Membership,
    StopFlag,
    add_zenoh_args,
    configure_runtime,
    install_signal_handlers,
    make_config,
    setup_logging,
)

log = logging.getLogger("falconet.router")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago on `host`."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def client_endpoint(listen: str) -> str:
    """The endpoint a local client uses to reach a router listening on `listen` (0.0.0.0 -> 127.0.0.1)."""
    proto, _, addr = listen.partition("/")
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]", "::", ""):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


class Router:
    """A router session listening on `listen` (and optionally connected to other routers)."""

    def __init__(self, listen: list[str], connect: list[str] | None = None, config_file: str | None = None) -> None:
        if not listen:
            raise ValueError("a router needs at least one --listen endpoint")
        self.listen = list(listen)
        self.connect = list(connect or [])
        self.config_file = config_file
        self.session: zenoh.Session | None = None

    @property
    def endpoint(self) -> str:
        """Where local clients connect."""
        return client_endpoint(self.listen[0])

    def open(self) -> Router:
        conf = make_config("router", self.connect, self.listen, self.config_file)
        configure_runtime()  # no effect if this process already opened a session
        try:
            self.session = zenoh.open(conf)
        except Exception as exc:
            raise ConnectionError(f"cannot start a router listening on {', '.join(self.listen)}: {exc}") from None
        return self

    def close(self) -> None:
        if self.session is not None:
            try:
                self.session.close()
            finally:
                self.session = None

    def __enter__(self) -> Router:
        return self.open() if self.session is None else self

    def __exit__(self, *_exc) -> None:
        self.close()


def local_router(host: str = "127.0.0.1", attempts: int = 5, config_file: str | None = None) -> Router:
    """An open router on a free loopback port (retried if another process takes the port first)."""
    last: Exception | None = None
    for _ in range(attempts):
        router = Router([f"tcp/{host}:{free_port(host)}"], config_file=config_file)
        try:
            return router.open()
        except ConnectionError as exc:
            last = exc
    raise ConnectionError(f"no free port for a router on {host} after {attempts} attempts: {last}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="falconet router", description="A Zenoh router for falconet processes (runs until SIGINT/SIGTERM)."
    )
    add_zenoh_args(p, run_required=False)
    p.set_defaults(run=None)
    args = p.parse_args(argv)
    setup_logging(args.log_level, "router")
    listen = args.listen or [DEFAULT_LISTEN]
    stop = StopFlag()
    install_signal_handlers(stop)
    try:
        router = Router(listen, args.connect, args.zenoh_config).open()
    except (ValueError, ConnectionError) as exc:
        log.error("%s", exc)
        return 2 if isinstance(exc, ValueError) else 1
    with router:
        prefix = f"falconet/{args.run}/alive/**" if args.run else "falconet/*/alive/**"
        members = Membership(
            router.session, prefix, lambda key, alive: log.info("%s %s", "up  " if alive else "gone", key)
        )
        log.info("router listening on %s (clients: --connect %s)", ", ".join(listen), router.endpoint)
        stop.wait(None)
        members.close()
        log.info("router stopping (%s)", stop.reason)
    return 0


if __name__ == "__main__":
    sys.exit(main())
