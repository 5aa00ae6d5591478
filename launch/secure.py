"""Secured deployment: per-run credentials and a router ACL with default deny (docs/secure.md).

`generate` writes a fresh password per identity (router, launcher, store, world, every agent), the router's
user dictionary and access control, and one Zenoh config per identity; `load` reads and checks such a
directory. The ACL allows each identity only what its role does (ROLE_RULES) and denies everything else. The
store maps the agent id in a key (``store/predict/<agent>``, ``store/learn/<agent>``) to that agent's field, so
"an agent uses only its mapped fields" is "an agent uses only its own store keys".
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from launch.config import RunConfig
from wire import check_name

MANIFEST = "secure.json"
DICTIONARY = "users.txt"
FORMAT = "falconet-secure"
VERSION = 1
ROLES = ("router", "launcher", "store", "world", "agent")

# Zenoh 1.x access-control message types.
MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
_WATCH = ("declare_liveliness_subscriber", "liveliness_query")

# What each role may send to the router (ingress), as (messages, keys under falconet/<run>/); "{agent}" is
# the agent's own id. Every role may watch liveliness tokens and subscribe to the control message. What an
# identity sends is the security boundary: an agent may publish only its own action and learn keys, query only
# its own predict, info and snapshot keys, subscribe only to its own observations and the fields' deltas and
# declare only its own liveliness token; only the store may declare the store's queryables, reply or publish
# deltas; only the world may publish observations
# and trial rows; only the world and the launcher may publish the control message. What the router sends to an
# identity (egress) is allowed for the run's keys (access_control): it carries other processes'
# declarations, without which a client's declared publishers and queriers send nothing, and data only reaches
# a client through a subscription or a query the ingress rules let in.
ROLE_RULES: dict[str, tuple[tuple[tuple[str, ...], tuple[str, ...]], ...]] = {
    "launcher": (
        (("put",), ("control",)),
        (("declare_subscriber",), ("world/trials", "control")),
        (("query",), ("store/stats",)),
    ),
    "store": (
        (("declare_queryable", "reply"), ("store/predict/*", "store/info/*", "store/snapshot/*", "store/stats")),
        (("declare_subscriber",), ("store/learn/*", "store/learns/*", "control")),
        (("put",), ("store/delta/*",)),
        (("liveliness_token",), ("alive/store",)),
    ),
    "world": (
        (("put",), ("obs/*", "world/trials", "control")),
        (("declare_subscriber",), ("act/*", "control")),
        (("query",), ("store/stats",)),
        (("liveliness_token",), ("alive/world",)),
    ),
    "agent": (
        (("put",), ("act/{agent}", "store/learn/{agent}", "store/learns/{agent}")),
        (("declare_subscriber",), ("obs/{agent}", "store/delta/*", "control")),
        (("query",), ("store/predict/{agent}", "store/info/{agent}", "store/snapshot/{agent}")),
        (("liveliness_token",), ("alive/agent/{agent}",)),
    ),
}


def run_names(base_run: str, seeds: Iterable[int]) -> list[str]:
    """The run name of each seed, as launch.distributed names them: ``<base>-s<seed>``."""
    return [check_name("run name", f"{base_run}-s{int(seed)}") for seed in seeds]


def username(role: str, agent: str | None = None) -> str:
    """The identity of a role: the role's name, or ``agent-<id>`` for an agent."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; roles: {', '.join(ROLES)}")
    if (role == "agent") != (agent is not None):
        raise ValueError("an agent id is needed for role 'agent', and only for it")
    return f"agent-{check_name('agent id', agent)}" if agent is not None else role


def access_control(runs: list[str], agents: list[str]) -> dict[str, Any]:
    """The router's ``access_control`` section for these runs and agents (default deny)."""
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    roots = [f"falconet/{check_name('run name', run)}" for run in runs]

    def identity(user: str, role_rules, agent: str | None) -> None:
        ids = []
        entries = [*role_rules, (_WATCH, ("alive/**",))]
        for n, (messages, keys) in enumerate(entries):
            ids.append(f"{user}/in{n}")
            rules.append(
                {
                    "id": ids[-1],
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": list(messages),
                    "key_exprs": [f"{root}/{key.format(agent=agent)}" for root in roots for key in keys],
                }
            )
        ids.append(f"{user}/out")
        rules.append(
            {
                "id": ids[-1],
                "permission": "allow",
                "flows": ["egress"],
                "messages": list(MESSAGES),
                "key_exprs": [f"{root}/**" for root in roots],
            }
        )
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "rules": ids, "subjects": [user]})

    for role in ("launcher", "store", "world"):
        identity(username(role), ROLE_RULES[role], None)
    for agent in agents:
        identity(username("agent", agent), ROLE_RULES["agent"], agent)
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


@dataclass(frozen=True)
class SecureSetup:
    """The files of one secured deployment (written by `generate`)."""

    directory: Path
    base_run: str
    runs: tuple[str, ...]
    agents: tuple[str, ...]

    def config_path(self, role: str, agent: str | None = None) -> str:
        """The Zenoh config file of a role (``agent`` needs the agent id)."""
        user = username(role, agent)
        if agent is not None and agent not in self.agents:
            raise ValueError(f"agent {agent!r} has no identity in {self.directory} (agents: {', '.join(self.agents)})")
        return str(self.directory / f"{user}.json5")

    def check(self, runs: list[str], agents: list[str]) -> None:
        """ValueError naming what a run needs that these files do not cover."""
        missing_runs = sorted(set(runs) - set(self.runs))
        missing_agents = sorted(set(agents) - set(self.agents))
        if missing_runs or missing_agents:
            what = [f"run(s) {', '.join(missing_runs)}"] if missing_runs else []
            what += [f"agent(s) {', '.join(missing_agents)}"] if missing_agents else []
            raise ValueError(
                f"the secure files in {self.directory} do not cover {' and '.join(what)} (they "
                f"cover runs {', '.join(self.runs)} and agents {', '.join(self.agents)}); make "
                f"them with `falconet secure-config` for this run"
            )


def generate(directory: str | Path, base_run: str, seeds: Iterable[int], agents: Iterable[str]) -> SecureSetup:
    """Write fresh credentials, the ACL and one config per identity into `directory` (replacing its files).

    `directory` gets mode 0700 and every file 0600:

    - ``users.txt``: the router's user/password dictionary, one ``user:password`` line per identity;
    - ``router.json5``: the router's own credentials, the dictionary's path, and the access control;
    - ``launcher.json5``, ``store.json5``, ``world.json5``, ``agent-<id>.json5``: one identity each (its user
      name and password, nothing else), loaded by that process with ``--zenoh-config``;
    - ``secure.json``: the manifest (base run, run names, agents, user names; no secrets).

    Every password is new (``secrets.token_urlsafe``, 192 bits). The router refuses a client whose user name and
    password are not in the dictionary: the session never opens.
    """
    directory = Path(directory).resolve()
    runs, agents = run_names(check_name("run name", base_run), seeds), [check_name("agent id", a) for a in agents]
    if not runs or not agents:
        raise ValueError("a secured deployment needs at least one seed and one agent")
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    identities = [
        ("router", None),
        ("launcher", None),
        ("store", None),
        ("world", None),
        *(("agent", a) for a in agents),
    ]
    passwords = {username(role, agent): secrets.token_urlsafe(24) for role, agent in identities}
    _write(directory / DICTIONARY, "".join(f"{user}:{pw}\n" for user, pw in passwords.items()))
    for user, pw in passwords.items():
        conf: dict[str, Any] = {"transport": {"auth": {"usrpwd": {"user": user, "password": pw}}}}
        if user == "router":
            conf["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(directory / DICTIONARY)
            conf["access_control"] = access_control(runs, agents)
        _write(directory / f"{user}.json5", json.dumps(conf, indent=2) + "\n")
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "base_run": base_run,
        "runs": runs,
        "agents": agents,
        "users": list(passwords),
    }
    _write(directory / MANIFEST, json.dumps(manifest, indent=2) + "\n")
    return SecureSetup(directory, base_run, tuple(runs), tuple(agents))


def load(directory: str | Path) -> SecureSetup:
    """The setup that `generate` wrote into `directory`; ValueError naming what is missing or wrong."""
    directory = Path(directory).resolve()
    path = directory / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(
            f"{path}: not a falconet secure manifest ({exc}); make one with `falconet secure-config`"
        ) from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
        raise ValueError(f"{path}: not a version-{VERSION} {FORMAT} manifest")
    try:
        setup = SecureSetup(
            directory,
            check_name("run name", manifest["base_run"]),
            tuple(check_name("run name", r) for r in manifest["runs"]),
            tuple(check_name("agent id", a) for a in manifest["agents"]),
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path}: malformed manifest ({exc!r})") from None
    for role in ("router", "launcher", "store", "world"):
        _must_exist(setup.config_path(role))
    for agent in setup.agents:
        _must_exist(setup.config_path("agent", agent))
    return setup


def team_agents(config: RunConfig) -> list[str]:
    """The agent ids of a RunConfig's world (what the launcher starts)."""
    from world_server.domains import make

    env = make(config.domain, **config.world_options)
    try:
        return list(env.possible_agents)
    finally:
        env.close()


def setup_for_run(config: RunConfig, base_run: str, secure_dir: str | None) -> SecureSetup:
    """`falconet run --secure`: fresh files in OUT/secure; `--secure-dir DIR`: the files there, checked."""
    agents = team_agents(config)
    if secure_dir is None:
        return generate(Path(config.out) / "secure", base_run, config.seed_list, agents)
    setup = load(secure_dir)
    setup.check(run_names(base_run, config.seed_list), agents)
    return setup


def _write(path: Path, text: str) -> None:
    """Write a file readable by its owner only (0600, also when it existed with wider permissions)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)


def _must_exist(path: str) -> None:
    if not os.path.isfile(path):
        raise ValueError(f"{path} is missing; make the secure files with `falconet secure-config`")


__all__ = [
    "SecureSetup",
    "generate",
    "load",
    "access_control",
    "run_names",
    "username",
    "team_agents",
    "setup_for_run",
    "ROLE_RULES",
    "MESSAGES",
]
