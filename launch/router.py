"""The router: a Zenoh session in router mode, embedded by the launcher or run alone (docs/distributed.md).

`falconet router --listen tcp/0.0.0.0:7447` runs one until SIGINT/SIGTERM and logs the falconet processes
that come and go (their liveliness tokens). `zenohd` with the same JSON5 config is the production alternative.
"""

from __future__ import annotations

import argparse
import logging
import socket
import sys
from collections.abc import Callable

import zenoh

from wire import Membership, StopFlag, add_zenoh_args, check_name, configure_runtime, make_config
from wire.cli import Exit, run_service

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

    def __exit__(self, *_exc: object) -> None:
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


def build_parser(prog: str = "falconet router") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog, description="A Zenoh router for falconet processes (runs until SIGINT/SIGTERM)."
    )
    add_zenoh_args(
        p,
        run_required=False,
        run_default=None,
        transport=False,
        helps={
            "listen": f"endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; default {DEFAULT_LISTEN})",
            "connect": "another router to connect to (repeatable)",
            "run": "log only the processes of this run (default: of every run)",
        },
    )
    return p


def _prepare(args: argparse.Namespace) -> Callable[[StopFlag], int]:
    """The router's body (ValueError: bad arguments)."""
    router = Router(args.listen or [DEFAULT_LISTEN], args.connect, args.zenoh_config)
    if args.run is not None:
        check_name("--run", args.run)
    return lambda stop: _serve(router, args.run, stop)


def _serve(router: Router, run: str | None, stop: StopFlag) -> int:
    """Open the router, log the falconet processes that come and go until `stop` is set."""
    with router:
        session = router.session
        assert session is not None  # entering the router opened it
        prefix = f"falconet/{run}/alive/**" if run else "falconet/*/alive/**"
        members = Membership(session, prefix, lambda key, alive: log.info("%s %s", "up  " if alive else "gone", key))
        log.info("router listening on %s (clients: --connect %s)", ", ".join(router.listen), router.endpoint)
        stop.wait(None)
        members.close()
        log.info("router stopping (%s)", stop.reason)
    return Exit.OK


def main(argv: list[str] | None = None, prog: str = "falconet router") -> int:
    return run_service(build_parser(prog), argv, "router", _prepare, log)


if __name__ == "__main__":
    sys.exit(main())
