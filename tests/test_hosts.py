"""Many hosts, simulated (launch.hosts, docs/hosts.md): `falconet run --hosts K` spreads the agents over K network
namespaces; the options are checked, a run fails clearly where namespaces cannot be made, 12 echo agents over
4 namespaces complete with each agent in its own namespace, and the namespaces are removed after a run and
after an interrupted one."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import threading
from typing import Any

import pytest
import zenoh
from helpers import falconet, run_falconet
from test_two_hosts import REPO, assert_removed, skip_without_namespaces

from launch.config import RunConfig
from launch.distributed import DistributedOptions, run_distributed
from launch.hosts import Hosts, ip
from wire import Keys, callback

WAIT = 60.0  # seconds: upper bound of every wait for something that must happen


@pytest.mark.integration
def test_the_hosts_option_is_checked():
    assert DistributedOptions().hosts == 1
    bad: Any
    for bad in (0, -1, 65, 2.5, True):
        with pytest.raises(ValueError, match="--hosts must be an integer from 1 to 64"):
            DistributedOptions(hosts=bad)
        with pytest.raises(ValueError, match="--hosts must be an integer from 1 to 64"):
            Hosts(bad)
    with pytest.raises(ValueError, match="--hosts K > 1 runs its own router"):
        DistributedOptions(hosts=2, connect=["tcp/127.0.0.1:7447"])
    proc = run_falconet("run", "echo", "--trials", "1", "--hosts", "0", timeout=60)
    assert proc.returncode == 2 and "--hosts must be an integer from 1 to 64, got 0" in proc.stderr, proc.stderr


@pytest.mark.integration
def test_a_run_fails_clearly_when_it_cannot_create_namespaces(tmp_path):
    """Without `ip` on the PATH the run stops before any process starts, naming what is missing."""
    env = {**os.environ, "PATH": str(tmp_path)}  # the interpreter's path is absolute; `ip` is not found
    proc = subprocess.run(
        falconet("run", "echo", "--trials", "1", "--hosts", "2", "--out", str(tmp_path / "out")),
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        cwd=REPO,
    )
    assert proc.returncode == 1, proc.stderr
    assert "--hosts needs `ip` (iproute2)" in proc.stderr
    assert not (tmp_path / "out" / "logs").exists()


def _namespace_of(pid: int) -> str:
    """The name (under /run/netns) of the network namespace process `pid` is in, or "host" for none named."""
    inode = os.stat(f"/proc/{pid}/ns/net").st_ino
    for name in os.listdir("/run/netns"):
        if os.stat(f"/run/netns/{name}").st_ino == inode:
            return name
    return "host"


@pytest.mark.integration
@pytest.mark.netns
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_twelve_echo_agents_over_four_namespaces(tmp_path):
    """Each agent runs in the namespace distributed.json assigns it (round-robin), checked from /proc while the
    run goes on; the run has no missing action and its namespaces are gone afterwards."""
    skip_without_namespaces()
    out = tmp_path / "echo12"
    seen: dict[str, str] = {}  # agent -> the namespace its process was in after the first trial
    looked = threading.Event()

    def live(session: zenoh.Session, run: str):
        def on_row(_sample: zenoh.Sample) -> None:
            if looked.is_set():
                return
            for pid_file in (out / "logs" / run).glob("agent-*.pid"):
                seen[pid_file.stem.removeprefix("agent-")] = _namespace_of(int(pid_file.read_text()))
            seen["launcher"] = _namespace_of(os.getpid())
            looked.set()

        sub = session.declare_subscriber(Keys(run).trials, callback(on_row))
        return sub.undeclare

    config = RunConfig("echo", trials=3, mode="distributed", out=str(out), domain_options={"n_agents": 12})
    options = DistributedOptions(run="hosts12", hosts=4, log_level="WARNING")
    (result,), (summary,) = run_distributed(config, options, stream=io.StringIO(), live=live)
    assert summary["missing"] == 0 and summary["decisions"] == 12 * summary["env_steps"] > 0
    assert len(result.rows) == 3
    hosts = summary["hosts"]
    names = [h["namespace"] for h in hosts["namespaces"]]
    assert len(set(names)) == 4 and all(n.startswith("falconet-") for n in names)
    assert hosts["agents"] == {f"agent_{i}": names[i % 4] for i in range(12)}
    assert looked.is_set()
    assert seen == {**hosts["agents"], "launcher": "host"}
    assert_removed(names, [h["veth"] for h in hosts["namespaces"]])


@pytest.mark.integration
@pytest.mark.netns
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_an_interrupted_run_removes_its_namespaces(tmp_path):
    """SIGINT while the trials run: the launcher stops and deletes its namespaces and veths."""
    skip_without_namespaces()
    out = tmp_path / "out"
    launcher = subprocess.Popen(
        falconet("run", "echo", "--option", "n_agents=2", "--hosts", "2", "--trials", "100000", "--out", str(out)),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        assert launcher.stderr is not None
        for line in launcher.stderr:  # a progress line: a trial is played, so every agent is up
            if "] trial " in line:
                break
        (run_dir,) = (out / "logs").iterdir()
        namespaces = {_namespace_of(int(p.read_text())) for p in run_dir.glob("agent-*.pid")}
        assert len(namespaces) == 2 and "host" not in namespaces
        veths = [line.split()[1].rstrip(":").split("@")[0] for line in ip("-o", "link", "show").stdout.splitlines()]
        veths = [v for v in veths if v.startswith("fh") and f"falconet-{v[2:]}" in namespaces]
        assert len(veths) == 2
        launcher.send_signal(signal.SIGINT)
        launcher.communicate(timeout=WAIT)
        assert launcher.returncode == 130
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert_removed(sorted(namespaces), veths)
