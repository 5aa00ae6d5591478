"""BusWatcher: a live view's subscriber to a distributed run (one seed's run name); it never puts.

What it reads (wire.keys): the world's trial rows (``world/trials``) and control message, the liveliness tokens
(``alive/**``: which of store, world and agents are up, and how often each came back, i.e. was restarted),
the store's stats now and then (its invalid-message count), and, for one sampled trial at a time, every
observation and action (``obs/*``, ``act/*``): from the first observation of a trial until every agent's done
observation and every action before it are in (or the next trial begins). The board is that trial played again locally from its world seed and the actions seen, so it
shows what the world computed (a missing action plays the domain's default, as in the world).
The obs/act subscribers exist only while a trial is sampled, so between samples the run sends this process
nothing but its rows. Zenoh's callbacks only append to a bounded inbox (the oldest item dropped when full);
one thread of its own decodes and feeds the hub.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Any

import zenoh

from launch.live.hub import LiveHub
from launch.results import outcome_label
from wire import Act, Control, Keys, Membership, Obs, Stats, TrialRecord, WireError, callback, payload_bytes
from world_server.domains import DOMAINS, make, trial_seed

log = logging.getLogger("falconet.live")

MAX_REPLAY_STEPS = 100_000


class BusWatcher:
    """Feed `hub` from run `run` on `session` until `close()` (module docstring).

    Args:
        session: an open Zenoh session that reaches the run's router.
        run: the run name of one seed (the world's `--run`, e.g. NAME-s0).
        hub: the live state to fill.
        domain, world_options: how to play a sampled trial again for the board; domain None: guessed from
            the agents' ids once their tokens are seen (no board when no domain has exactly those agents).
        inbox_size: messages held between two looks of the watcher's thread (the oldest dropped beyond).
        stats_every_s: seconds between two stats queries to the store.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        hub: LiveHub,
        domain: str | None = None,
        world_options: dict[str, Any] | None = None,
        inbox_size: int = 4096,
        stats_every_s: float = 2.0,
    ) -> None:
        self.session, self.keys, self.hub = session, Keys(run), hub
        self.domain, self.world_options = domain, dict(world_options or {})
        self.stats_every_s = stats_every_s
        self._inbox: collections.deque[tuple[str, str, bytes]] = collections.deque(maxlen=inbox_size)
        self._wake = threading.Event()
        self._closed = threading.Event()
        self.store_invalid: int | None = None
        self.world_invalid: int | None = None
        self.agent_invalid: dict[str, int] = {}
        self.finished = False  # the world published its control message
        self._sample: dict[str, Any] | None = None  # the trial being recorded
        self._sample_subs: list[Any] = []
        self._expected: list[str] | None = None
        self._last_trial: int | None = None  # the last finished trial seen (rows come in trial order)
        self._guessed_from: tuple[str, ...] | None = None  # the agents of the last failed domain guess
        k = self.keys
        self._subs = [
            session.declare_subscriber(k.trials, callback(lambda s: self._post("row", s))),
            session.declare_subscriber(k.control, callback(lambda s: self._post("control", s))),
        ]
        self._members = Membership(session, k.alive_all, lambda key, alive: self._wake.set())
        self._thread = threading.Thread(target=self._work, name=f"falconet-live-{run}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread and undeclare every subscriber."""
        self._closed.set()
        self._wake.set()
        self._thread.join(10.0)
        self._stop_sampling()
        for sub in self._subs:
            sub.undeclare()
        self._members.close()

    # ------------------------------------------------------------------ Zenoh's thread: enqueue only

    def _post(self, kind: str, sample: zenoh.Sample) -> None:
        self._inbox.append((kind, str(sample.key_expr), payload_bytes(sample.payload)))
        self._wake.set()

    # ------------------------------------------------------------------ the watcher's thread

    def _work(self) -> None:
        next_stats = 0.0
        while not self._closed.is_set():
            self._wake.wait(0.25)
            self._wake.clear()
            while self._inbox:
                kind, key, payload = self._inbox.popleft()
                try:
                    self._handle(kind, key, payload)
                except (WireError, ValueError) as exc:
                    log.debug("live view: %s on %s ignored: %s", kind, key, exc)
            if self._sample is None and not self.finished and self.hub.wants_board() and self._board_domain():
                self._start_sampling()
            if time.monotonic() >= next_stats and not self.finished:
                next_stats = time.monotonic() + self.stats_every_s
                self._query_stats()
            self._publish_health()

    def _handle(self, kind: str, key: str, payload: bytes) -> None:
        if kind == "row":
            rec = TrialRecord.decode(payload, key)
            self._last_trial = rec.trial
            self.hub.trial(rec.seed, rec.trial, rec.success, rec.nodes)
        elif kind == "control":
            msg = Control.decode(payload, key)
            self.finished = True
            counts = msg.summary.get("invalid_messages")
            if isinstance(counts, dict):  # the world's summary: {"world": n, "store": n, "agents": {id: n}}
                world, store, agents = counts.get("world"), counts.get("store"), counts.get("agents")
                self.world_invalid = world if isinstance(world, int) else self.world_invalid
                self.store_invalid = store if isinstance(store, int) else self.store_invalid
                if isinstance(agents, dict):
                    self.agent_invalid.update({a: n for a, n in agents.items() if isinstance(n, int)})
            self.hub.update_config(status=f"world {msg.command}" + (f": {msg.reason}" if msg.reason else ""))
            self._stop_sampling()
        elif kind == "obs":
            self._on_obs(self.keys.agent_of(key, "obs"), Obs.decode(payload, key))
        elif kind == "act":
            self._on_act(self.keys.agent_of(key, "act"), Act.decode(payload, key))

    # ------------------------------------------------------------------ the sampled trial

    def _board_domain(self) -> str | None:
        if self.domain is not None:
            return self.domain
        agents = tuple(self._agents())
        if agents != self._guessed_from:  # guess again only when the agents change
            self._guessed_from = agents
            self.domain = guess_domain(list(agents))
            if self.domain is not None:
                self.hub.domain = self.domain
                self.hub.update_config(domain=self.domain)
        return self.domain

    def _start_sampling(self) -> None:
        k = self.keys
        # early: actions of a trial whose first observation has not arrived yet (it may come after them)
        self._sample = {"trial": None, "seed": 0, "actions": {}, "done": {}, "ends": {}, "early": {}}
        self._sample_subs = [
            self.session.declare_subscriber(f"{k.root}/obs/*", callback(lambda s: self._post("obs", s))),
            self.session.declare_subscriber(k.act_all, callback(lambda s: self._post("act", s))),
        ]

    def _stop_sampling(self) -> None:
        for sub in self._sample_subs:
            sub.undeclare()
        self._sample_subs, self._sample = [], None

    def _on_obs(self, agent: str, obs: Obs) -> None:
        sample = self._sample
        if sample is None:
            return
        if sample["trial"] is None:
            if obs.step != 0:
                return  # joined in the middle of a trial: wait for the next one's first observation
            # obs.trial is the attempt number on the wire, which runs ahead of the trial after a voided
            # attempt; the trial played is the one after the last finished one
            played = self._last_trial + 1 if self._last_trial is not None else 1 if obs.trial == 1 else None
            if played is None:
                return  # joined late and no trial row seen yet: which trial this is is not known
            sample["trial"], sample["played"], sample["seed"] = obs.trial, played, obs.seed
            sample["actions"] = sample["early"].pop(obs.trial, {})
        if obs.trial != sample["trial"]:
            if obs.trial > sample["trial"]:  # the next attempt began before every done observation was seen
                self._finish_sample()
            return
        if obs.done:
            sample["done"][agent] = bool(obs.success)
            sample["ends"][agent] = obs.step
            self._finish_when_complete()

    def _finish_when_complete(self) -> None:
        """Draw the sampled trial once every agent's done observation and every action before it are in: an
        action can arrive after the world's next observation, as they come from different processes (over
        peers, on different links); a trial whose actions never all arrive ends at the next one's start."""
        sample = self._sample
        assert sample is not None
        env_agents = self._env_agents()
        if env_agents is None or not set(sample["done"]) >= set(env_agents):
            return
        actions = sample["actions"]
        if all(a in actions.get(s, {}) for a, end in sample["ends"].items() for s in range(end)):
            self._finish_sample()

    def _on_act(self, agent: str, act: Act) -> None:
        if act.done and act.invalid is not None:
            self.agent_invalid[agent] = act.invalid
        sample = self._sample
        if sample is None or act.done or act.action is None:
            return
        if sample["trial"] is None:
            early = sample["early"]
            if act.trial not in early:
                early.clear()  # only the newest trial's actions can belong to the trial sampled next
            early.setdefault(act.trial, {}).setdefault(act.step, {})[agent] = act.action
            return
        if act.trial != sample["trial"]:
            return
        sample["actions"].setdefault(act.step, {})[agent] = act.action
        if sample["done"]:
            self._finish_when_complete()

    def _env_agents(self) -> list[str] | None:
        """The world's agents (None while the domain is not known)."""
        if self._expected is None and self._board_domain():
            assert self.domain is not None
            self._expected = list(make(self.domain, **self.world_options).possible_agents)
        return self._expected

    def _finish_sample(self) -> None:
        sample = self._sample
        self._stop_sampling()
        if sample is None or sample["trial"] is None or self.domain is None:
            return
        frames = replay_frames(self.domain, self.world_options, sample["seed"], sample["played"], sample["actions"])
        outcomes = list(sample["done"].values())
        wins = sum(outcomes) / len(outcomes) if outcomes else 0.0
        self.hub.board(sample["seed"], sample["played"], frames, outcome_label(wins))

    # ------------------------------------------------------------------ health

    def _agents(self) -> list[str]:
        head = f"{self.keys.root}/alive/agent/"
        return sorted(key[len(head) :] for key in self._members.alive() if key.startswith(head))

    def _query_stats(self) -> None:
        try:
            for reply in self.session.get(self.keys.stats, timeout=1.0):
                if reply.ok is not None:
                    self.store_invalid = Stats.decode(payload_bytes(reply.ok.payload), self.keys.stats).invalid
        except (WireError, zenoh.ZError) as exc:
            log.debug("live view: stats query failed: %s", exc)

    def _publish_health(self) -> None:
        k, members = self.keys, self._members
        alive = members.alive()
        expected = self._env_agents() or []
        agents = sorted(set(expected) | set(self._agents()) | set(self.agent_invalid))
        named = [("store", k.alive_store, self.store_invalid), ("world", k.alive_world, self.world_invalid)]
        named += [(f"agent {a}", k.alive_agent(a), self.agent_invalid.get(a)) for a in agents]
        self.hub.health(
            {
                name: {
                    "alive": key in alive,
                    "restarts": max(0, members.appearances(key) - 1),
                    "invalid": invalid,
                }
                for name, key, invalid in named
            }
        )


def replay_frames(
    domain: str, options: dict[str, Any], seed: int, trial: int, actions: dict[int, dict[str, int]]
) -> list[str]:
    """The text pictures of trial `trial` of seed `seed` played with `actions` (step -> agent -> action; a
    missing one is the domain's default action, as in the world server)."""
    env = make(domain, **options)
    default = int(getattr(env, "default_action", 0))
    env.reset(seed=trial_seed(seed, trial))
    frames = [env.text()]
    step = 0
    while env.agents and step < MAX_REPLAY_STEPS:
        env.step({a: int(actions.get(step, {}).get(a, default)) for a in env.agents})
        step += 1
        frames.append(env.text())
    env.close()
    return frames


def guess_domain(agents: list[str]) -> str | None:
    """The one domain whose default world has exactly these agents (None: none or several)."""
    if not agents:
        return None
    found = [name for name in sorted(DOMAINS) if sorted(make(name).possible_agents) == sorted(agents)]
    return found[0] if len(found) == 1 else None
