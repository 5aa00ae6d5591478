"""Peer transport (wire/session.py, docs/distributed.md, "Transport"): direct links between peers found through
the router's gossip, their listen endpoints, when a run falls back to client transport, and distributed runs
over peers (16 echo agents; minefield against the in-process runner; agents in another network namespace).
"""

from __future__ import annotations

import io
import json
import queue
import secrets
import signal
import socket

import pytest
import zenoh
from helpers import falconet, run_falconet
from test_two_hosts import REPO, two_hosts  # noqa: F401 (the fixture of a second simulated host)

from launch.config import RunConfig
from launch.distributed import DistributedOptions, child_transport, run_distributed
from launch.inprocess import run_inprocess
from launch.router import free_port, local_router
from launch.secure import generate
from wire import callback, is_loopback, make_config, open_session, payload_bytes, wait_for_tokens
from wire.session import config_from_args, peer_listen, resolve_transport

pytestmark = pytest.mark.timeout(180)

WAIT = 10.0  # seconds: upper bound of every wait for something that must happen


def _peer(endpoint: str) -> zenoh.Session:
    return open_session(make_config("peer", [endpoint], [], None, connect_timeout=5.0))


def _get(session: zenoh.Session, key: str) -> list[bytes]:
    return [payload_bytes(r.ok.payload) for r in session.get(key, timeout=WAIT) if r.ok is not None]


# ------------------------------------------------------------------------------------------ configuration


def test_peers_gossip_and_listen_on_the_route_to_the_router():
    conf = make_config("peer", ["tcp/127.0.0.1:7447"], [], None, 3.0)
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    gossip = json.loads(conf.get_json("scouting/gossip"))
    assert gossip["enabled"] is True and gossip["autoconnect"]["peer"] == ["router", "peer"]
    assert gossip["autoconnect_strategy"]["peer"]["to_peer"] == "greater-zid"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    # like a client, a peer that finds no router within --connect-timeout fails to open
    assert json.loads(conf.get_json("connect/exit_on_failure")) is True
    assert json.loads(conf.get_json("connect/timeout_ms")) == 3000
    explicit = make_config("peer", ["tcp/127.0.0.1:7447"], ["tcp/127.0.0.1:7600"])
    assert json.loads(explicit.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7600"]
    assert json.loads(make_config("client", ["tcp/127.0.0.1:7447"]).get_json("scouting/gossip/enabled")) is False
    assert json.loads(make_config("router", [], ["tcp/127.0.0.1:7447"]).get_json("scouting/gossip/enabled")) is True


def test_a_peer_listens_on_a_routable_address_of_its_own_host():
    assert peer_listen(["tcp/127.0.0.1:7447"]) == ["tcp/127.0.0.1:0"]
    assert peer_listen(["unixsock-stream//tmp/router.sock"]) == ["tcp/127.0.0.1:0"]
    assert peer_listen([]) == ["tcp/127.0.0.1:0"]
    (endpoint,) = peer_listen(["tcp/192.0.2.1:7447"])  # TEST-NET-1: routed like any remote host
    host = endpoint.removeprefix("tcp/").rsplit(":", 1)[0]
    if host == "127.0.0.1":
        pytest.skip("this host has no route off the machine")
    assert not is_loopback(endpoint) and host != "0.0.0.0"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))  # an address of this host


def test_secured_processes_use_client_transport(tmp_path, monkeypatch):
    setup = generate(tmp_path / "secure", "sec", [0], ["a"])
    agent_file = setup.config_path("agent", "a")
    monkeypatch.delenv("FALCONET_TRANSPORT", raising=False)
    assert resolve_transport(None, agent_file) == "client"
    assert resolve_transport("client", agent_file) == "client"
    with pytest.raises(ValueError, match="bypass the router's access control"):
        resolve_transport("peer", agent_file)
    assert resolve_transport("peer", None) == "peer"
    monkeypatch.setenv("FALCONET_TRANSPORT", "peer")
    assert resolve_transport(None, None) == "peer" and resolve_transport(None, agent_file) == "client"
    monkeypatch.setenv("FALCONET_TRANSPORT", "carrier-pigeon")
    with pytest.raises(ValueError, match="FALCONET_TRANSPORT must be one of peer, client"):
        resolve_transport(None, None)


def test_the_services_take_the_transport_flag():
    import agent_node.node

    args = agent_node.node.build_parser().parse_args(["--id", "a", "--run", "r", "--transport", "peer"])
    assert json.loads(config_from_args(args).get_json("mode")) == "peer"
    args = agent_node.node.build_parser().parse_args(["--id", "a", "--run", "r", "--transport", "client"])
    assert json.loads(config_from_args(args).get_json("mode")) == "client"


def test_peer_transport_with_secure_is_refused_before_anything_starts(tmp_path):
    out = tmp_path / "out"
    proc = run_falconet(
        "run", "echo", "--trials", "1", "--secure", "--transport", "peer", "--out", str(out), timeout=60
    )
    assert proc.returncode == 2, proc.stderr
    assert "--transport peer with --secure" in proc.stderr
    assert not (out / "logs").exists()


def test_replica_runs_default_to_peers_and_central_runs_to_clients(monkeypatch):
    monkeypatch.delenv("FALCONET_TRANSPORT", raising=False)
    assert DistributedOptions().transport == "peer"
    assert DistributedOptions(policy="central").transport == "client"
    monkeypatch.setenv("FALCONET_TRANSPORT", "client")
    assert DistributedOptions().transport == "client"


def test_runs_fall_back_to_client_transport_where_peers_cannot_link(tmp_path):
    peer = DistributedOptions(transport="peer")
    assert child_transport(peer, ["tcp/127.0.0.1:7447"]) == "peer"
    assert child_transport(DistributedOptions(transport="client"), ["tcp/10.0.0.1:7447"]) == "client"
    # remote agents cannot reach processes that listen on loopback: the local ones stay clients
    remote = DistributedOptions(transport="peer", remote_agents=["vehicle"])
    assert child_transport(remote, ["tcp/127.0.0.1:7447"]) == "client"
    assert child_transport(remote, ["tcp/10.0.0.1:7447"]) == "peer"
    secured = DistributedOptions(transport="peer", secure=generate(tmp_path / "s", "r", [0], ["vehicle"]))
    assert child_transport(secured, ["tcp/127.0.0.1:7447"]) == "client"
    with pytest.raises(ValueError, match="--transport must be one of peer, client"):
        DistributedOptions(transport="router")


# ------------------------------------------------------------------------------------------- direct links


@pytest.mark.integration
def test_peers_link_directly_and_keep_talking_without_the_router():
    """Two peers of one router find each other through its gossip; once linked, a get between them needs no
    router: it still succeeds after the router has closed."""
    router = local_router()
    server, querier = _peer(router.endpoint), _peer(router.endpoint)
    try:

        def on_query(q: zenoh.Query) -> None:
            with q:
                q.reply(q.key_expr, b"pong")

        server.declare_queryable("t/ping", callback(on_query))
        token = server.liveliness().declare_token("t/alive/server")
        assert not wait_for_tokens(querier, ["t/alive/server"], WAIT)
        assert str(server.info.zid()) in {str(z) for z in querier.info.peers_zid()}
        assert _get(querier, "t/ping") == [b"pong"]
        router.close()
        assert _get(querier, "t/ping") == [b"pong"]
        token.undeclare()
    finally:
        querier.close()
        server.close()
        router.close()


@pytest.mark.integration
def test_clients_and_peers_reach_each_other_through_the_router(router):
    peer = _peer(router.endpoint)
    client = open_session(make_config("client", [router.endpoint], [], None, 5.0))
    try:
        inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        peer.declare_subscriber("t/mixed", callback(lambda s: inbox.put(payload_bytes(s.payload))))
        token = peer.liveliness().declare_token("t/alive/peer")
        assert not wait_for_tokens(client, ["t/alive/peer"], WAIT)
        client.put("t/mixed", b"from the client")
        assert inbox.get(timeout=WAIT) == b"from the client"
        token.undeclare()
    finally:
        client.close()
        peer.close()


# ---------------------------------------------------------------------------------------- runs over peers


@pytest.mark.slow
@pytest.mark.integration
def test_sixteen_echo_agents_complete_over_peers_with_no_missing_action(router, tmp_path):
    config = RunConfig(
        "echo", trials=5, mode="distributed", out=str(tmp_path / "echo16"), domain_options={"n_agents": 16}
    )
    options = DistributedOptions(connect=[router.endpoint], run="peers16", transport="peer", log_level="WARNING")
    (result,), (summary,) = run_distributed(config, options, stream=io.StringIO())
    assert summary["missing"] == 0 and summary["decisions"] == 16 * summary["env_steps"] > 0
    assert len(result.rows) == 5
    store_log = (tmp_path / "echo16" / "logs" / "peers16-s0" / "store.log").read_text()
    assert "Traceback" not in store_log


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("policy", ["central", "replica"])
def test_minefield_over_peers_plays_the_in_process_trials(router, tmp_path, policy):
    """Over peers, one agent's learns and predicts share one link to the store, so the trials are the
    in-process ones (a replica with --max-lag 0). The world's node count after a trial travels on its own link
    to the store: a central agent's last learns of the trial may not be in it yet (never more than those), a
    replica agent holds its done ack until the store has applied them, so its counts are the in-process ones."""
    config = RunConfig("minefield", trials=100, mode="distributed", out=str(tmp_path / "d"))
    options = DistributedOptions(
        connect=[router.endpoint], run=f"peermf-{policy}", transport="peer", policy=policy, max_lag=0
    )
    (dist,), (summary,) = run_distributed(config, options, stream=io.StringIO())
    (local,) = run_inprocess(RunConfig("minefield", trials=100))
    assert summary["missing"] == 0
    same = lambda res: [(r.trial, r.success, r.steps, round(r.epsilon, 12)) for r in res.rows]  # noqa: E731
    assert same(dist) == same(local)
    if policy == "replica":
        assert [r.nodes for r in dist.rows] == [r.nodes for r in local.rows]
    previous = 0
    for d, lo in zip(dist.rows, local.rows):
        assert previous <= d.nodes <= lo.nodes, (d, lo)
        previous = lo.nodes


@pytest.mark.netns
@pytest.mark.slow
@pytest.mark.integration
def test_agents_in_another_namespace_link_directly_as_peers(two_hosts, processes, tmp_path):  # noqa: F811
    """The router on the host end of a veth pair, store and world on this side, three shepherds in the other
    namespace, everyone a peer: each listens on its own end of the veth (the route to the router), and the
    run completes, which it can only do over direct links (the router relays nothing between peers)."""
    endpoint = f"tcp/{two_hosts.host_ip}:{free_port(two_hosts.host_ip)}"
    run, out = f"peers{secrets.token_hex(2)}", tmp_path / "out"
    agents = ["shepherd-0", "shepherd-1", "shepherd-2"]
    router = processes.spawn("router", falconet("router", "--listen", endpoint), cwd=REPO)
    launcher = processes.spawn(
        "launcher",
        falconet(
            "run", "herding", "--trials", "3", "--remote-agents", ",".join(agents), "--connect", endpoint,
            "--run", run, "--out", str(out), "--transport", "peer",
        ),
        cwd=REPO,
    )  # fmt: skip
    shepherds = [
        processes.spawn(
            agent,
            [
                "ip", "netns", "exec", two_hosts.ns,
                *falconet(
                    "agent", "--connect", endpoint, "--run", f"{run}-s0", "--id", agent, "--connect-timeout", "30",
                    "--transport", "peer",
                ),
            ],
            cwd=REPO,
        )
        for agent in agents
    ]  # fmt: skip
    assert launcher.wait(120) == 0, launcher.log()
    for shepherd in shepherds:
        assert shepherd.wait(30) == 0, shepherd.log()
    router.send_signal(signal.SIGTERM)
    assert router.wait(20) == 0, router.log()
    assert len((out / "trials.csv").read_text().strip().splitlines()) == 1 + 3
    world_log = (out / "logs" / f"{run}-s0" / "world.log").read_text()
    assert "all 3 agent(s) and the store are up" in world_log


# ---------------------------------------------------------------------------------------------- bench modes


def test_bench_modes_refuses_an_unknown_override_or_a_repeated_label():
    from launch.tools.bench_modes import check_modes

    with pytest.raises(ValueError, match="DistributedOptions has no field warp"):
        check_modes((("fast", {"warp": 9}),))
    with pytest.raises(ValueError, match="distinct"):
        check_modes((("a", {}), ("a", {"transport": "peer"})))


@pytest.mark.slow
@pytest.mark.integration
def test_bench_modes_runs_the_same_trials_in_every_mode():
    from launch.tools.bench_modes import MODES, bench_modes, format_modes

    result = bench_modes("echo", trials=3, domain_options={"n_agents": 2})
    assert [r["mode"] for r in result["rows"]] == ["in-process", *(label for label, _ in MODES)]
    for row in result["rows"]:
        assert row["env_steps"] == 30 and row["env_steps_per_s"] > 0 and row["missing"] == 0
    assert result["rows"][1]["vs_first_distributed"] == 1.0
    assert "replica over peers" in format_modes(result)
