"""Separate hosts, simulated: the agents run in a network namespace of their own.

The fixtures create network namespaces `falconet-<random>` joined to this one by veth pairs on private /30s
(launch.hosts, docs/hosts.md): the host end stays in this namespace, the other end goes into the new one. Here
the router listens on the host end only, the launcher (store and world) connects to it there, and the three
shepherds are started inside the namespace with `ip netns exec`, so their only way to the router is the veth
link, as from another machine. The namespaces and veth pairs are always removed. Skipped, with the reason,
when `ip` is missing or a namespace cannot be created (not root, no CAP_NET_ADMIN).
"""

from __future__ import annotations

import secrets
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from helpers import falconet

from launch.hosts import Host, Hosts, ip, unavailable
from launch.router import free_port

pytestmark = [pytest.mark.integration, pytest.mark.netns, pytest.mark.slow, pytest.mark.timeout(150)]

REPO = Path(__file__).resolve().parents[1]
AGENTS = ["shepherd-0", "shepherd-1", "shepherd-2"]


def skip_without_namespaces() -> None:
    """Skip the test, with the reason, where no network namespace can be created."""
    why = unavailable()
    if why is not None:
        pytest.skip(f"cannot simulate other hosts: {why}")


def assert_removed(names: list[str], veths: list[str]) -> None:
    """None of these namespaces and veths is left."""
    namespaces, links = ip("netns", "list").stdout, ip("-o", "link", "show").stdout
    for ns in names:
        assert ns not in namespaces, f"network namespace {ns} left behind"
    for veth in veths:
        assert veth not in links, f"veth {veth} left behind"


@contextmanager
def simulated_hosts(count: int) -> Iterator[Hosts]:
    """`count` namespaces (launch.hosts.Hosts), checked to be gone afterwards; skips where none can be made."""
    skip_without_namespaces()
    hosts = Hosts(count).open()
    try:
        yield hosts
    finally:
        hosts.close()
        assert_removed([h.ns for h in hosts.hosts], [h.host_if for h in hosts.hosts])


@pytest.fixture
def two_hosts() -> Iterator[Host]:
    """A network namespace joined to this one by a veth pair (its name `ns`, addresses `host_ip`, `ns_ip`)."""
    with simulated_hosts(1) as hosts:
        yield hosts.hosts[0]


def test_herding_with_agents_on_another_host(two_hosts, processes, tmp_path):
    """Router on the host end of the veth, store and world on this side, the three shepherds behind the veth:
    the run completes and every process exits 0."""
    endpoint = f"tcp/{two_hosts.host_ip}:{free_port(two_hosts.host_ip)}"
    run, out = f"hosts{secrets.token_hex(2)}", tmp_path / "out"
    # every client retries the router for --connect-timeout, so the start order needs no waiting
    router = processes.spawn("router", falconet("router", "--listen", endpoint), cwd=REPO)
    launcher = processes.spawn(
        "launcher",
        falconet(
            "run",
            "herding",
            "--trials",
            "3",
            "--remote-agents",
            ",".join(AGENTS),
            "--connect",
            endpoint,
            "--run",
            run,
            "--out",
            str(out),
            "--join-timeout",
            "60",
        ),
        cwd=REPO,
    )
    agents = [
        processes.spawn(
            agent,
            [
                "ip",
                "netns",
                "exec",
                two_hosts.ns,
                *falconet(
                    "agent", "--connect", endpoint, "--run", f"{run}-s0", "--id", agent, "--connect-timeout", "30"
                ),
            ],
            cwd=REPO,
        )
        for agent in AGENTS
    ]
    assert launcher.wait(120) == 0, launcher.log()
    for agent in agents:
        assert agent.wait(30) == 0, agent.log()
    router.send_signal(signal.SIGTERM)
    assert router.wait(20) == 0, router.log()
    rows = (out / "trials.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3, rows
    world_log = (out / "logs" / f"{run}-s0" / "world.log").read_text()
    assert "all 3 agent(s) and the store are up" in world_log
    for agent in AGENTS:  # the agents really were in the other namespace, talking to the host end
        assert "the run is done" in (tmp_path / f"{agent}.log").read_text()
    text = router.log()
    assert "up   falconet/" in text and f"alive/agent/{AGENTS[0]}" in text
