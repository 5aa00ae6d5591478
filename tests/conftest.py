"""Fixtures shared by the test modules: a router, child processes, a free endpoint and trial-row subscribers. The
helpers they are built from are in tests/helpers.py; the markers are registered in pyproject.toml
(docs/testing.md)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from helpers import Processes, TrialRows

from launch.router import Router, free_port, local_router
from wire import Keys


@pytest.fixture(scope="module")
def router() -> Iterator[Router]:
    """A router in this process on a free loopback port, shared by the tests of a module."""
    r = local_router()
    yield r
    r.close()


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[Processes]:
    """Child processes logging to tmp_path/NAME.log; whatever still runs at teardown is killed."""
    p = Processes(tmp_path)
    yield p
    p.cleanup()


@pytest.fixture
def procs(processes: Processes, router: Router) -> Processes:
    """`processes` whose falconet nodes (`procs.start`) connect to the module's router."""
    processes.endpoint = router.endpoint
    return processes


@pytest.fixture
def free_endpoint() -> str:
    """A loopback TCP endpoint whose port was free a moment ago, for a router the test starts itself."""
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def trial_rows(router: Router) -> Iterator[Callable[[Keys], TrialRows]]:
    """`trial_rows(keys)`: the run's trial rows, from a subscriber on the router's session closed at teardown."""
    session = router.session
    assert session is not None, "the router is closed"
    opened: list[TrialRows] = []

    def subscribe(keys: Keys) -> TrialRows:
        opened.append(TrialRows(session, keys))
        return opened[-1]

    yield subscribe
    for rows in opened:
        rows.close()
