"""The command-line spine of every falconet program: one table of defaults (DEFAULTS), one set of exit codes
(Exit), the flags several programs share (add_flag; the session flags: wire.session.add_zenoh_args) and `run_service`, the main of the
world server, the policy store and the agent node. docs/cli.md lists every command with its flags."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from wire.session import CONNECT_TIMEOUT, StopFlag, add_zenoh_args, run_process, setup_logging


class Exit(IntEnum):
    """The exit status of every falconet program."""

    OK = 0
    FAILED = 1
    """The run failed: a process crashed or stopped answering, a connection could not be made or was lost."""
    USAGE = 2
    """Bad usage or configuration (a flag, an option, a value); nothing was started."""
    NEVER_CAME = 3
    """A service waited for a peer (the store, the agents) that never came; a restart would only repeat it."""
    INTERRUPTED = 130
    """Stopped by Ctrl-C or SIGTERM before the run was complete (a run can be resumed)."""


@dataclass(frozen=True)
class Defaults:
    """The default of every flag that more than one program (or a program and a class) takes."""

    trials: int = 1000
    join_timeout: float = 60.0
    action_timeout: float = 5.0
    stats_timeout: float = 10.0
    predict_timeout: float = 10.0
    connect_timeout: float = CONNECT_TIMEOUT
    rejoin_timeout: float = 0.0
    """A world started alone waits for nothing that left; the launcher restarts what crashed and passes
    `supervised_rejoin_timeout`."""
    supervised_rejoin_timeout: float = 30.0
    store_wait: float = 0.0
    """An agent started alone exits when the store is gone; the launcher passes `supervised_store_wait`."""
    supervised_store_wait: float = 30.0
    snapshot_interval: float = 30.0
    max_restarts: int = 3
    restart_backoff: float = 0.5
    checkpoint_every: int = 100
    policy: str = "replica"
    """Of a distributed run: agents predict on replicas of their fields ("replica") or ask the store ("central")."""
    max_lag: int = 1
    """Replica: an agent's own learns it may predict without (docs/distributed.md, "Replicas")."""


DEFAULTS = Defaults()
POLICIES = ("replica", "central")  # the --policy of a distributed run, its store and its agents

# flag name -> (type, metavar, help without the default); the default comes from DEFAULTS
_FLAGS: dict[str, tuple[type, str, str]] = {
    "join_timeout": (float, "S", "seconds to wait for the liveliness tokens of the peers a process needs"),
    "action_timeout": (float, "S", "seconds the world waits for the actions of one step"),
    "stats_timeout": (float, "S", "seconds the world waits for the store's node counts after a trial"),
    "predict_timeout": (float, "S", "seconds a predict waits for the store's reply"),
    "rejoin_timeout": (float, "S", "seconds the world waits, before a trial, for the store and agents that left"),
    "store_wait": (
        float,
        "S",
        "seconds a predict that found no store waits for it to come back, then is sent again (0: exit 1 at once)",
    ),
    "snapshot_interval": (float, "S", "seconds between the store's snapshots"),
    "max_restarts": (int, "N", "restarts allowed per child process that crashed or was killed"),
    "restart_backoff": (float, "S", "seconds before a child's first restart, doubled for each further one"),
    "checkpoint_every": (int, "N", "in-process: checkpoint each seed every N trials"),
    "max_lag": (
        int,
        "K",
        "replica: an agent never predicts with more than K of its own learns not yet in its replica; it waits for "
        "the store's deltas (0: a 1-agent run equals the in-process one)",
    ),
}


def add_flag(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    name: str,
    help: str | None = None,
    default: Any = None,
) -> None:
    """Add the flag `--name` (underscores become dashes) with its type and DEFAULTS' value (or `default`)."""
    kind, metavar, text = _FLAGS[name]
    value = getattr(DEFAULTS, name) if default is None else default
    parser.add_argument(
        f"--{name.replace('_', '-')}",
        type=kind,
        default=value,
        metavar=metavar,
        help=f"{help or text} (default {value:g})",
    )


def add_policy_flag(parser: argparse.ArgumentParser | argparse._ArgumentGroup, help: str) -> None:
    """Add `--policy` (one of POLICIES, default DEFAULTS.policy); `help` says what each choice means here."""
    parser.add_argument(
        "--policy", choices=POLICIES, default=DEFAULTS.policy, help=f"{help} (default {DEFAULTS.policy})"
    )


def run_service(
    parser: argparse.ArgumentParser,
    argv: list[str] | None,
    name: str | Callable[[argparse.Namespace], str],
    prepare: Callable[[argparse.Namespace], Callable[[StopFlag], int]],
    log: logging.Logger,
) -> int:
    """The main of a service process: parse `argv` (a bad flag exits Exit.USAGE), set up logging as `name`,
    `prepare(args)` returns the body (a ValueError there is bad usage: Exit.USAGE, nothing started), then the
    body runs with the signal handlers and the parent watchdog of run_process (an exception: Exit.FAILED)."""
    args = parser.parse_args(argv)
    setup_logging(args.log_level, name(args) if callable(name) else name)
    try:
        body = prepare(args)
    except ValueError as exc:
        log.error("%s", exc)
        return Exit.USAGE
    return run_process(body, args.exit_with_parent, log, Exit.FAILED)


__all__ = ["DEFAULTS", "POLICIES", "Defaults", "Exit", "add_flag", "add_zenoh_args", "run_service"]
