"""Separate hosts, simulated: the agents run in a network namespace of their own.

The test creates a namespace `falconet-<random>` and a veth pair with a private /30 (10.203.<x>.0/30, x
random and not in use here): the host end 10.203.<x>.1 stays in this namespace, the other end 10.203.<x>.2
goes into the new one. The router listens on the host end only, the launcher (store and world) connects to it
there, and the three shepherds are started inside the namespace with `ip netns exec`, so their only way to
the router is the veth link, as from another machine. The namespace and the veth pair are always removed.
Skipped, with the reason, when `ip` is missing or the namespace cannot be created (not root, no
CAP_NET_ADMIN).
"""

from __future__ import annotations

import random
import secrets
import shutil
import signal
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest
from helpers import falconet

from launch.router import free_port

pytestmark = [pytest.mark.integration, pytest.mark.netns, pytest.mark.slow, pytest.mark.timeout(150)]

REPO = Path(__file__).resolve().parents[1]
AGENTS = ["shepherd-0", "shepherd-1", "shepherd-2"]


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


def _free_subnet() -> int:
    """x such that no address of this namespace lies in 10.203.x.0/24."""
    used = _ip("-4", "-o", "addr", "show").stdout
    for _ in range(50):
        x = random.randint(1, 254)
        if f" 10.203.{x}." not in used:
            return x
    pytest.skip("no free 10.203.x.0/24 subnet for the test's veth pair")


@pytest.fixture
def two_hosts():
    """A network namespace joined to this one by a veth pair; yields its name and both addresses."""
    if shutil.which("ip") is None:
        pytest.skip("`ip` (iproute2) is not installed: cannot simulate a second host")
    tag = secrets.token_hex(3)
    ns, host_if, ns_if = f"falconet-{tag}", f"fh{tag}", f"fn{tag}"
    made_ns = made_link = False
    try:
        r = _ip("netns", "add", ns)
        if r.returncode != 0:
            pytest.skip(f"cannot create a network namespace (needs root or CAP_NET_ADMIN): {r.stderr.strip()}")
        made_ns = True
        r = _ip("link", "add", host_if, "type", "veth", "peer", "name", ns_if)
        if r.returncode != 0:
            pytest.skip(f"cannot create a veth pair: {r.stderr.strip()}")
        made_link = True
        x = _free_subnet()
        host_ip, ns_ip = f"10.203.{x}.1", f"10.203.{x}.2"
        for cmd in (
            ["link", "set", ns_if, "netns", ns],
            ["addr", "add", f"{host_ip}/30", "dev", host_if],
            ["link", "set", host_if, "up"],
            ["netns", "exec", ns, "ip", "addr", "add", f"{ns_ip}/30", "dev", ns_if],
            ["netns", "exec", ns, "ip", "link", "set", ns_if, "up"],
            ["netns", "exec", ns, "ip", "link", "set", "lo", "up"],
        ):
            r = _ip(*cmd)
            assert r.returncode == 0, f"ip {' '.join(cmd)}: {r.stderr.strip()}"
        yield SimpleNamespace(ns=ns, host_ip=host_ip, ns_ip=ns_ip)
    finally:
        if made_link:
            _ip("link", "del", host_if)  # removes both ends (the peer is in the namespace, if it got there)
        if made_ns:
            _ip("netns", "del", ns)
        assert ns not in _ip("netns", "list").stdout, f"network namespace {ns} left behind"
        assert host_if not in _ip("-o", "link", "show").stdout, f"veth {host_if} left behind"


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
