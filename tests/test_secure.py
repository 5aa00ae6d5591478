"""The secured deployment (launch/secure.py, docs/secure.md): credentials and a default-deny router ACL.

A real router in this process loads the generated router config; every client is a real session that opens
with one generated identity. A refused message is shown absent without sleeps: after it, the same session
sends an allowed message on the same link (the router handles one link's messages in order) and the test
waits for that one, then for an allowed message on the refused key from its rightful sender; only the
rightful one may have arrived.
"""

from __future__ import annotations

import json
import queue
import stat
from pathlib import Path

import pytest
import zenoh
from helpers import falconet, read_csv, run_falconet

from launch.router import local_router
from launch.secure import SecureSetup, generate, load, run_names
from wire import Keys, callback, make_config, open_session, payload_bytes, wait_for_tokens

pytestmark = pytest.mark.timeout(120)

AGENTS = ["agent-0", "agent-1"]
WAIT = 10.0  # seconds: upper bound of every wait for a message that must arrive


@pytest.fixture(scope="module")
def setup(tmp_path_factory) -> SecureSetup:
    return generate(tmp_path_factory.mktemp("secure") / "secure", "sec", [0], AGENTS)


@pytest.fixture(scope="module")
def router(setup):
    r = local_router(config_file=setup.config_path("router"))
    yield r
    r.close()


@pytest.fixture
def keys(setup) -> Keys:
    return Keys(setup.runs[0])


@pytest.fixture
def as_role(setup, router):
    """Open a client session with a role's identity; all are closed at teardown."""
    opened: list[zenoh.Session] = []

    def open_as(role: str, agent: str | None = None) -> zenoh.Session:
        opened.append(
            open_session(
                make_config("client", [router.endpoint], [], setup.config_path(role, agent), connect_timeout=5.0)
            )
        )
        return opened[-1]

    yield open_as
    for s in opened:
        s.close()


class Inbox:
    """(key, payload) of every sample a subscriber receives."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.seen: list[tuple[str, bytes]] = []
        self.sub = session.declare_subscriber(
            key_expr, callback(lambda s: self.q.put((str(s.key_expr), payload_bytes(s.payload))))
        )

    def wait_for(self, key: str, payload: bytes) -> list[tuple[str, bytes]]:
        """Wait until (key, payload) arrives; returns everything received so far."""
        while (key, payload) not in self.seen:
            try:
                self.seen.append(self.q.get(timeout=WAIT))
            except queue.Empty:
                raise AssertionError(f"{key} {payload!r} did not arrive within {WAIT} s; got {self.seen}") from None
        return self.seen


def _flush(sender: zenoh.Session, world_acts: Inbox, keys: Keys, tag: bytes) -> None:
    """Everything `sender` (agent-0) sent before has been handled by the router: its own action gets there."""
    sender.put(keys.act("agent-0"), tag)
    world_acts.wait_for(keys.act("agent-0"), tag)


def _replies(session: zenoh.Session, key: str) -> list[bytes]:
    out = []
    for reply in session.get(key, timeout=WAIT):
        out.append(payload_bytes(reply.ok.payload) if reply.ok is not None else b"error")
    return out


def _serve(session: zenoh.Session, key_expr: str, answer: bytes, asked: list[str]) -> zenoh.Queryable:
    def on_query(q: zenoh.Query) -> None:
        asked.append(str(q.key_expr))
        with q:
            q.reply(q.key_expr, answer)

    return session.declare_queryable(key_expr, callback(on_query))


# ------------------------------------------------------------------------------------------------- files


def test_files_are_private_and_each_holds_one_identity(setup):
    d = setup.directory
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    files = sorted(p.name for p in d.iterdir())
    assert files == sorted(
        [
            "users.txt",
            "secure.json",
            "router.json5",
            "launcher.json5",
            "store.json5",
            "world.json5",
            "agent-agent-0.json5",
            "agent-agent-1.json5",
        ]
    )
    assert all(stat.S_IMODE((d / f).stat().st_mode) == 0o600 for f in files)
    users = dict(line.split(":", 1) for line in (d / "users.txt").read_text().splitlines())
    assert set(users) == {"router", "launcher", "store", "world", "agent-agent-0", "agent-agent-1"}
    assert len(set(users.values())) == len(users) and all(len(pw) >= 32 for pw in users.values())
    mine = json.loads(Path(setup.config_path("agent", "agent-0")).read_text())
    assert mine == {"transport": {"auth": {"usrpwd": {"user": "agent-agent-0", "password": users["agent-agent-0"]}}}}
    router_conf = json.loads(Path(setup.config_path("router")).read_text())
    assert router_conf["access_control"]["default_permission"] == "deny"
    assert router_conf["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(d / "users.txt")
    again = load(d)
    assert again == setup
    again.check(run_names("sec", [0]), AGENTS)
    with pytest.raises(ValueError, match=r"do not cover run\(s\) sec-s1 and agent\(s\) agent-2"):
        again.check(run_names("sec", [0, 1]), [*AGENTS, "agent-2"])
    with pytest.raises(ValueError, match="agent 'agent-9' has no identity"):
        setup.config_path("agent", "agent-9")


# ------------------------------------------------------------------------------------------ authentication


@pytest.mark.parametrize(
    "auth",
    [None, ("agent-agent-0", "not-the-password"), ("mallory", "x")],
    ids=["no-credentials", "wrong-password", "unknown-user"],
)
@pytest.mark.integration
def test_client_without_valid_credentials_cannot_connect(setup, router, tmp_path, auth):
    """The router refuses the link: the session never opens (open fails at the connect timeout)."""
    path = tmp_path / "client.json5"
    conf = {} if auth is None else {"transport": {"auth": {"usrpwd": {"user": auth[0], "password": auth[1]}}}}
    path.write_text(json.dumps(conf))
    with pytest.raises(ConnectionError, match=r"cannot open a Zenoh session .*Unable to connect"):
        open_session(make_config("client", [router.endpoint], [], str(path), connect_timeout=1.0))
    # the same router takes the rightful identity
    open_session(make_config("client", [router.endpoint], [], setup.config_path("agent", "agent-0"), 1.0)).close()


# ----------------------------------------------------------------------------------------------- the ACL


@pytest.mark.integration
@pytest.mark.parametrize("case", ["act", "obs", "control", "learn", "trials"])
def test_a_put_outside_the_role_is_refused(as_role, router, keys, case):
    """agent-0 publishes another agent's action or learn, an observation, a control message or a trial row:
    none reaches its subscriber; the rightful publisher's message on the same key does."""
    key, listener_role, rightful_role = {
        "act": (keys.act("agent-1"), ("world",), ("agent", "agent-1")),
        "obs": (keys.obs("agent-1"), ("agent", "agent-1"), ("world",)),
        "control": (keys.control, ("agent", "agent-1"), ("world",)),
        "learn": (keys.learn("agent-1"), ("store",), ("agent", "agent-1")),
        "trials": (keys.trials, None, ("world",)),  # the launcher's session in the router
    }[case]
    sessions: dict[tuple, zenoh.Session] = {}

    def role(r: tuple) -> zenoh.Session:  # one session per role
        if r not in sessions:
            sessions[r] = as_role(*r)
        return sessions[r]

    world, agent0, rightful = role(("world",)), role(("agent", "agent-0")), role(rightful_role)
    listener = router.session if listener_role is None else role(listener_role)
    world_acts, inbox = Inbox(world, keys.act_all), Inbox(listener, key)
    # both subscriptions are in place once a token declared after them is seen (one link, in order)
    tokens = {keys.alive_world: world}
    if listener_role not in (None, ("world",)):
        tokens[keys.alive_agent("agent-1") if listener_role[0] == "agent" else keys.alive_store] = listener
    declared = [s.liveliness().declare_token(k) for k, s in tokens.items()]
    assert not wait_for_tokens(router.session, list(tokens), WAIT)
    agent0.put(key, b"impostor")
    _flush(agent0, world_acts, keys, b"after")
    rightful.put(key, b"rightful")
    assert [p for k, p in inbox.wait_for(key, b"rightful") if k == key] == [b"rightful"]
    for t in declared:
        t.undeclare()


@pytest.mark.integration
def test_an_agent_queries_only_its_own_store_keys(as_role, keys):
    """agent-0's predict and info on agent-1's keys (and the store's stats) get no reply and never reach the
    store; on its own keys the store answers."""
    store, agent0, agent1 = as_role("store"), as_role("agent", "agent-0"), as_role("agent", "agent-1")
    asked: list[str] = []
    served = [_serve(store, k, b"store", asked) for k in (keys.predict_all, keys.info_all, keys.stats)]
    token = store.liveliness().declare_token(keys.alive_store)
    assert not wait_for_tokens(agent0, [keys.alive_store], WAIT)
    assert _replies(agent1, keys.predict("agent-1")) == [b"store"]  # the store serves
    for key in (keys.predict("agent-1"), keys.info("agent-1"), keys.stats):
        assert _replies(agent0, key) == [], key
    assert _replies(agent0, keys.predict("agent-0")) == _replies(agent0, keys.info("agent-0")) == [b"store"]
    assert asked == [keys.predict("agent-1"), keys.predict("agent-0"), keys.info("agent-0")]
    token.undeclare()
    for q in served:
        q.undeclare()


@pytest.mark.integration
def test_only_the_store_may_serve_the_store_keys(as_role, keys):
    """agent-0 declares the store's queryables and its liveliness token, and subscribes to agent-1's
    observations: nobody's get reaches its queryables, nobody sees the token, agent-1's observations do not
    reach it."""
    world, agent0, agent1 = as_role("world"), as_role("agent", "agent-0"), as_role("agent", "agent-1")
    world_acts = Inbox(world, keys.act_all)
    asked: list[str] = []
    impostor = [_serve(agent0, k, b"impostor", asked) for k in (keys.predict_all, keys.info_all, keys.stats)]
    tokens = [agent0.liveliness().declare_token(k) for k in (keys.alive_store, keys.alive_agent("agent-1"))]
    peek = Inbox(agent0, keys.obs("agent-1"))
    own = Inbox(agent0, keys.obs("agent-0"))
    _flush(agent0, world_acts, keys, b"declared")
    assert _replies(agent1, keys.predict("agent-1")) == []
    assert _replies(agent1, keys.info("agent-1")) == []
    assert _replies(world, keys.stats) == []
    assert asked == []
    alive = [str(r.ok.key_expr) for r in world.liveliness().get(f"{keys.root}/alive/**", timeout=WAIT) if r.ok]
    assert alive == []
    world.put(keys.obs("agent-1"), b"theirs")
    world.put(keys.obs("agent-0"), b"mine")
    own.wait_for(keys.obs("agent-0"), b"mine")
    assert peek.q.empty()
    for e in (*impostor, *tokens):
        e.undeclare()


# ----------------------------------------------------------------------------------------------- runs


@pytest.mark.slow
@pytest.mark.integration
def test_secure_run_completes(tmp_path):
    """`falconet run herding --secure` (2 seeds: 2 runs under one ACL): every process has its own identity;
    both runs finish."""
    out = tmp_path / "run"
    proc = run_falconet(
        "run", "herding", "--trials", "3", "--seeds", "2", "--run", "sr", "--secure", "--out", str(out), timeout=90
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert [(r["seed"], r["trial"]) for r in read_csv(out / "trials.csv")] == [(s, t) for s in "01" for t in "123"]
    setup = load(out / "secure")
    assert setup.agents == ("shepherd-0", "shepherd-1", "shepherd-2") and setup.runs == ("sr-s0", "sr-s1")
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in (out / "secure").iterdir())


@pytest.mark.slow
@pytest.mark.integration
def test_secure_config_for_separate_hosts(tmp_path, processes, free_endpoint):
    """The documented procedure: `falconet secure-config`, a standalone router with its file, the launcher
    joining it with --secure-dir, and one agent started on its own with only its file."""
    files = tmp_path / "secure"
    made = run_falconet("secure-config", "herding", "--run", "hosts", "--out", str(files), timeout=30)
    assert made.returncode == 0, made.stderr
    assert "falconet agent --connect" in made.stdout
    endpoint = free_endpoint
    processes.spawn("router", falconet("router", "--listen", endpoint, "--zenoh-config", str(files / "router.json5")))
    agent = processes.spawn(
        "agent",
        falconet(
            "agent",
            "--connect",
            endpoint,
            "--run",
            "hosts-s0",
            "--id",
            "shepherd-1",
            "--zenoh-config",
            str(files / "agent-shepherd-1.json5"),
        ),
    )
    out = tmp_path / "run"
    run = run_falconet(
        "run",
        "herding",
        "--trials",
        "3",
        "--connect",
        endpoint,
        "--secure-dir",
        str(files),
        "--remote-agents",
        "shepherd-1",
        "--out",
        str(out),
        timeout=90,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert len(read_csv(out / "trials.csv")) == 3
    assert agent.wait(20) == 0, agent.log()


@pytest.mark.integration
@pytest.mark.slow
def test_secure_flags_are_checked(tmp_path):
    for extra, message in (
        (["--zenoh-config", "x.json5"], "leave out --zenoh-config"),
        (["--mode", "inprocess"], "need --mode distributed"),
        (["--secure-dir", str(tmp_path)], "not a falconet secure manifest"),
        (["--connect", "tcp/127.0.0.1:9"], "pass --secure-dir DIR"),
    ):
        proc = run_falconet(
            "run", "herding", "--trials", "1", "--secure", *extra, "--out", str(tmp_path / "o"), timeout=30
        )
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr
