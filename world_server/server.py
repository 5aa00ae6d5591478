"""The world server: runs one domain in lock-step with its agents over Zenoh, trial by trial, voiding and
replaying a trial whose team changed, and records one row per trial. The entry points are `WorldServer` and
`main` (``python -m world_server``); the step protocol is in docs/distributed.md, "Semantics", voided trials,
rejoins and resume in docs/failures.md, "Trial accounting"."""

from __future__ import annotations

import argparse
import collections
import json
import logging
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from wire import (
    Act,
    Control,
    ErrorReply,
    Keys,
    Membership,
    Obs,
    Stats,
    StopFlag,
    TrialRecord,
    WireError,
    add_zenoh_args,
    callback,
    config_from_args,
    open_session,
    payload_bytes,
)
from wire.cli import DEFAULTS, Exit, add_flag, run_service
from wire.codec import MAX_ACTIONS, MAX_NUMBER, MAX_SEED, MAX_STATE_DIM
from wire.invalid import InvalidMessages
from world_server.domains import DOMAINS, make, score, trial_seed

log = logging.getLogger("falconet.world")

_ACT, _ALIVE, _STOP = range(3)


class Stopped(Exception):
    """SIGTERM/SIGINT or the parent went away."""


class RunAborted(Exception):
    """The run cannot go on (store gone, every agent gone, agents never came)."""


class Voided(Exception):
    """Agents of a trial attempt's team left before their trial ended; the attempt does not count."""

    def __init__(self, agents: list[str], step: int) -> None:
        super().__init__(f"{', '.join(repr(a) for a in agents)} left at step {step}")
        self.agents, self.step = agents, step


STATS_RETRIES = 3  # stats queries sent again after the store came back (with rejoin_timeout > 0)


class WorldServer:
    """One domain, one seed, `trials` trials over the bus (docs/distributed.md, "Semantics")."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        domain: str,
        options: dict[str, Any],
        seed: int,
        trials: int,
        stop: StopFlag,
        action_timeout: float = DEFAULTS.action_timeout,
        join_timeout: float = DEFAULTS.join_timeout,
        stats_timeout: float = DEFAULTS.stats_timeout,
        rows_path: str | Path | None = None,
        rejoin_timeout: float = DEFAULTS.rejoin_timeout,
        resume: bool = False,
    ) -> None:
        self.session, self.keys, self.stop = session, keys, stop
        self.rejoin_timeout, self.resume = float(rejoin_timeout), resume
        self.env = make(domain, **options)
        self.domain, self.seed, self.trials = domain, int(seed), int(trials)
        self.action_timeout, self.join_timeout, self.stats_timeout = action_timeout, join_timeout, stats_timeout
        self.rows_path = Path(rows_path) if rows_path else None
        self.agents: list[str] = list(self.env.possible_agents)
        self.index = {a: i for i, a in enumerate(self.agents)}
        self._act_keys = {str(keys.act(a)): a for a in self.agents}  # act key -> agent: no parse per action
        self.default_action = int(getattr(self.env, "default_action", 0))
        self.n_actions = {a: int(self.env.action_space(a).n) for a in self.agents}
        self._alive_key = {a: keys.alive_agent(a) for a in self.agents}
        self._cv = threading.Condition()
        self._inbox: collections.deque = collections.deque()  # what the callbacks received, in order
        self._awaiting: dict[str, tuple] = {}  # agent -> ("act", trial, step) | ("ack", trial) not yet in
        self._wake = False  # set by a callback when the main thread has to look
        self._outbox: list[tuple[Any, bytes]] = []  # the step's encoded observations
        self.epsilon = {a: 0.0 for a in self.agents}
        self.env_steps = self.decisions = self.missing = self.dropped = 0
        self.invalid = InvalidMessages(log)  # actions the codec rejects, or on the key of no agent of this world
        self.agent_invalid = {a: 0 for a in self.agents}  # each agent's count, from its latest done ack
        self.store_invalid = 0  # the store's, from its latest stats
        self.step_latency: list[float] = []
        self.rows: list[TrialRecord] = []
        self.attempt = 0  # the last attempt number used on the wire
        self.voids: list[dict[str, Any]] = []  # this process's void events (docs/failures.md, "Trial accounting")
        self._given_up: set[str] = set()  # agents not waited for until they come back
        self._team: set[str] = set()  # the agents of the attempt under way
        self._finished: set[str] = set()  # team members whose done observation went out in this attempt

    # ------------------------------------------------------------------ run

    def run(self) -> int:
        k, s = self.keys, self.session
        self.stop.on_set(lambda: self._post((_STOP,)))
        act_sub = s.declare_subscriber(k.act_all, callback(self._on_act))
        self.members = Membership(s, k.alive_all, lambda key, alive: self._post((_ALIVE, key, alive)))
        block = zenoh.CongestionControl.BLOCK
        self._obs_pub = {a: s.declare_publisher(k.obs(a), congestion_control=block) for a in self.agents}
        self._trial_pub = s.declare_publisher(k.trials, congestion_control=block)
        self._control_pub = s.declare_publisher(k.control, congestion_control=block)
        token = s.liveliness().declare_token(k.alive_world)
        try:
            if self.resume:
                self._load_rows()
            self._join()
            rows_file = open(self.rows_path, "a" if self.resume else "w") if self.rows_path else None
            try:
                self._play(rows_file)
            finally:
                if rows_file:
                    rows_file.close()
            self._control_pub.put(Control("done", summary=self.summary()).encode())
            log.info(
                "done: %d trials, %d env steps, %d decisions, %d missing actions; step p50 %.2f ms",
                len(self.rows),
                self.env_steps,
                self.decisions,
                self.missing,
                self.summary()["step_p50_ms"],
            )
            left = self.members.wait_gone(self._alive_key.values(), timeout=5.0)
            if left:
                log.warning("agents still up 5 s after 'done': %s", ", ".join(sorted(left)))
            return Exit.OK
        except RunAborted as exc:
            log.error("%s", exc)
            self._control_pub.put(Control("abort", reason=str(exc), summary=self.summary()).encode())
            return Exit.NEVER_CAME if "never came" in str(exc) else Exit.FAILED
        except Stopped:
            log.info("stopped (%s) after %d trials", self.stop.reason, len(self.rows))
            self._control_pub.put(
                Control("abort", reason=f"world server stopped ({self.stop.reason})", summary=self.summary()).encode()
            )
            return Exit.OK
        finally:
            token.undeclare()
            self.members.close()
            act_sub.undeclare()

    def _join(self) -> None:
        want = {self.keys.alive_store, *self._alive_key.values()}
        log.info(
            "waiting up to %.0f s for the store and %d agent(s): %s",
            self.join_timeout,
            len(self.agents),
            ", ".join(self.agents),
        )
        wake = self.stop.event
        self.stop.on_set(self.members.wake)
        missing = self.members.wait_for(want, self.join_timeout, wake)
        if self.stop.is_set():
            raise Stopped()
        if missing:
            names = (["the policy store"] if self.keys.alive_store in missing else []) + [
                f"agent {a!r}" for a in self.agents if self._alive_key[a] in missing
            ]
            raise RunAborted(
                f"{', '.join(names)} never came (waited {self.join_timeout:g} s for liveliness "
                f"tokens under {self.keys.root}/alive/)"
            )
        log.info("all %d agent(s) and the store are up", len(self.agents))

    def _load_rows(self) -> None:
        """--resume: the complete rows of the rows file (a partial last line, from a crash, is cut off)."""
        path = self.rows_path
        if path is None or not path.exists():
            return
        data = path.read_bytes()
        end = data.rfind(b"\n") + 1
        if end < len(data):
            log.warning("%s: a partial last line (%d bytes) is cut off", path, len(data) - end)
            with open(path, "r+b") as fh:
                fh.truncate(end)
        for n, line in enumerate(data[:end].decode().splitlines(), 1):
            if not line.strip():
                continue
            d = json.loads(line)
            row = TrialRecord.from_dict(d, f"{path}:{n}")
            if row.seed != self.seed or row.trial != len(self.rows) + 1:
                raise ValueError(
                    f"{path}:{n}: a row of seed {row.seed} trial {row.trial}, expected seed "
                    f"{self.seed} trial {len(self.rows) + 1}: not this run's rows"
                )
            self.rows.append(row)
            self.attempt = int(d.get("attempt", row.trial))
        self.env_steps = sum(r.steps for r in self.rows)
        self.decisions = sum(r.decisions for r in self.rows)
        self.missing = sum(r.missing for r in self.rows)
        log.info("resuming after trial %d (attempt %d) of %s", len(self.rows), self.attempt, path)

    def _await_team(self, trial: int) -> None:
        """Before an attempt: the store and the agents that left back (bounded by rejoin_timeout)."""
        alive, store, wake = self.members.is_alive, self.keys.alive_store, self.stop.event
        if not alive(store):
            if self.rejoin_timeout > 0:
                log.warning(
                    "before trial %d: waiting up to %g s for the policy store to come back", trial, self.rejoin_timeout
                )
            self.members.wait_for([store], self.rejoin_timeout, wake)
            if self.stop.is_set():
                raise Stopped()
            if not alive(store):
                raise RunAborted(
                    f"the policy store is gone (before trial {trial})"
                    + (f"; not back within {self.rejoin_timeout:g} s" if self.rejoin_timeout > 0 else "")
                )
        away = [a for a in self.agents if not alive(self._alive_key[a]) and a not in self._given_up]
        if away and self.rejoin_timeout > 0:
            log.warning(
                "before trial %d: waiting up to %g s for %s to come back",
                trial,
                self.rejoin_timeout,
                ", ".join(repr(a) for a in away),
            )
            self.members.wait_for([self._alive_key[a] for a in away], self.rejoin_timeout, wake)
            if self.stop.is_set():
                raise Stopped()
        for agent in away:
            if alive(self._alive_key[agent]):
                log.info("agent %r is back", agent)
            else:
                self._given_up.add(agent)
                log.warning(
                    "agent %r is not back (waited %g s): trial %d and later ones are played without it "
                    "until it comes back",
                    agent,
                    self.rejoin_timeout,
                    trial,
                )
        self._given_up = {a for a in self._given_up if not alive(self._alive_key[a])}
        if not any(alive(k) for k in self._alive_key.values()):
            raise RunAborted(f"every agent is gone (before trial {trial})")
        with self._cv:  # membership events so far are in self.members; a stale one must not void the attempt
            kept = [item for item in self._inbox if item[0] != _ALIVE]
            self._inbox.clear()
            self._inbox.extend(kept)

    def _play(self, rows_file) -> None:
        start = time.perf_counter() - (self.rows[-1].wall_s if self.rows else 0.0)
        trial, voids = len(self.rows) + 1, []
        while trial <= self.trials:
            self._await_team(trial)
            self.attempt += 1
            try:
                success, steps, decisions, missing = self.play_trial(trial, self.attempt)
            except Voided as exc:
                event = {"trial": trial, "attempt": self.attempt, "step": exc.step, "agents": exc.agents}
                self.voids.append(event)
                voids.append(event)
                log.warning("trial %d (attempt %d) voided: %s; it is played again", trial, self.attempt, exc)
                continue
            counts = self.node_counts()
            row = TrialRecord(
                self.seed,
                trial,
                success,
                steps,
                sum(counts.values()),
                float(np.mean([self.epsilon[a] for a in self.agents])),
                time.perf_counter() - start,
                decisions,
                missing,
                counts,
            )
            self.rows.append(row)
            if rows_file:  # first: a row seen on the bus is in the file, which a restarted world resumes after
                extra = {"attempt": self.attempt, **({"voided": voids} if voids else {})}
                rows_file.write(json.dumps({**row.to_dict(), **extra}) + "\n")
                rows_file.flush()
            self._trial_pub.put(row.encode())
            trial, voids = trial + 1, []
        self.wall_s = time.perf_counter() - start

    # ------------------------------------------------------------------ one trial

    def play_trial(self, trial: int, attempt: int | None = None) -> tuple[float, int, int, int]:
        """Mirror of launch.inprocess.play_trial over the bus: (success, env steps, decisions, missing).

        `attempt` (default `trial`) is the trial number the messages carry; raises Voided when the team
        changes (docs/failures.md, "Trial accounting").
        """
        env = self.env
        obs, infos = env.reset(seed=trial_seed(self.seed, trial))
        trial = trial if attempt is None else attempt  # from here on, the number on the wire
        self._team = {a for a in self.agents if self.members.is_alive(self._alive_key[a])}
        self._finished = set()
        for agent in env.agents:
            self._publish(agent, Obs(trial, 0, self.seed, self.index[agent], obs[agent], infos[agent]["action_mask"]))
        masks = {a: infos[a]["action_mask"] for a in env.agents}
        self._pending_acks: set[str] = set()
        self._send()
        actions, got = self._collect(trial, 0, masks)
        self._check_team(0)
        decisions, missing, steps, outcomes = got, len(actions) - got, 0, []
        while actions:
            obs, rewards, terminations, truncations, infos = env.step(actions)
            steps += 1
            masks = {}
            for agent, reward in rewards.items():
                if terminations[agent] or truncations[agent]:
                    success = bool(infos[agent].get("success", False))
                    outcomes.append(score(infos[agent]))
                    self._pending_acks.add(agent)
                    self._finished.add(agent)
                    self._publish(
                        agent,
                        Obs(
                            trial,
                            steps,
                            self.seed,
                            self.index[agent],
                            obs[agent],
                            infos[agent]["action_mask"],
                            reward,
                            True,
                            float(reward),
                            success,
                        ),
                    )
                else:
                    masks[agent] = infos[agent]["action_mask"]
                    self._publish(
                        agent, Obs(trial, steps, self.seed, self.index[agent], obs[agent], masks[agent], reward)
                    )
            self._send()
            actions, got = self._collect(trial, steps, masks)
            self._check_team(steps)
            decisions += got
            missing += len(actions) - got
        self._collect(trial, steps, {}, wait_acks=True)  # the remaining done acks (their epsilons)
        self._check_team(steps)
        self.env_steps += steps
        self.decisions += decisions
        self.missing += missing
        return float(np.mean(outcomes)), steps, decisions, missing

    def _check_team(self, step: int) -> None:
        """Raise Voided if a team member whose trial had not ended is gone."""
        alive = self.members.alive()
        left = sorted(a for a in self._team - self._finished if self._alive_key[a] not in alive)
        if left:
            raise Voided(left, step)

    def _publish(self, agent: str, obs: Obs) -> None:
        self._outbox.append((self._obs_pub[agent], obs.encode()))

    def _send(self) -> None:
        """Put the step's observations back to back (encoded first: they leave in one batch, one write)."""
        for pub, payload in self._outbox:
            pub.put(payload)
        self._outbox.clear()

    # ------------------------------------------------------------------ callbacks (Zenoh's network thread)

    def _post(self, item: tuple) -> None:
        """A membership change or a stop: always wakes the main thread."""
        with self._cv:
            self._inbox.append(item)
            self._wake = True
            self._cv.notify()

    def _on_act(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            agent = self._act_keys.get(key) or self.keys.agent_of(key, "act")
            if agent not in self.index:
                raise WireError(key, f"{agent!r} is not an agent of this world")
            msg = Act.decode(payload_bytes(sample.payload), key)
        except (WireError, ValueError) as exc:
            self.invalid.record("action", key, exc)
            return
        with self._cv:
            self._inbox.append((_ACT, agent, msg))
            if self._awaiting and _matches(self._awaiting.get(agent), msg):
                del self._awaiting[agent]
                if not self._awaiting:
                    self._wake = True
                    self._cv.notify()

    def _expect(self, trial: int, step: int, waiting: set[str], ack_waiting: set[str]) -> None:
        """What the callbacks wake the main thread for; what already came (the inbox) counts."""
        awaiting: dict[str, tuple] = {a: ("act", trial, step) for a in waiting}
        awaiting.update((a, ("ack", trial)) for a in ack_waiting)
        with self._cv:
            self._wake = False  # recomputed from what is in the inbox
            for item in self._inbox:
                if item[0] == _ACT and _matches(awaiting.get(item[1]), item[2]):
                    del awaiting[item[1]]
                elif item[0] != _ACT:
                    self._wake = True
            self._awaiting = awaiting
            if not awaiting:
                self._wake = True

    def _forget(self, still: set[str]) -> None:
        """Stop waking for agents the main thread no longer waits for (gone); wake at once if none is left."""
        with self._cv:
            for agent in [a for a in self._awaiting if a not in still]:
                del self._awaiting[agent]
            if not self._awaiting:
                self._wake = True

    def _take(self, timeout: float) -> list[tuple]:
        """The inbox, once a callback says so or after `timeout` seconds (then possibly empty)."""
        with self._cv:
            if not self._wake:
                self._cv.wait_for(lambda: self._wake, timeout)
            self._wake = False
            items = list(self._inbox)
            self._inbox.clear()
            return items

    def _collect(
        self, trial: int, step: int, masks: dict[str, np.ndarray], wait_acks: bool = False
    ) -> tuple[dict[str, int], int]:
        """Actions for (trial, step) of the agents in `masks` (and, with wait_acks, the done acks still owed).

        Waits until every live agent answered or `action_timeout` passed; done acks that arrive meanwhile are
        recorded. Returns (actions with defaults filled in, number of actions received).
        """
        t0 = time.perf_counter()
        alive = self.members.is_alive
        waiting = {a for a in masks if alive(self._alive_key[a])}
        pending = self._pending_acks
        ack_waiting = {a for a in pending if alive(self._alive_key[a])} if wait_acks else set()
        actions: dict[str, int] = {}
        deadline = time.monotonic() + self.action_timeout
        self._expect(trial, step, waiting, ack_waiting)
        items: collections.deque = collections.deque()
        while waiting or ack_waiting:
            if not items:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._forget(waiting | ack_waiting)
                items.extend(self._take(left))
                continue
            item = items.popleft()
            kind = item[0]
            if kind == _STOP:
                raise Stopped()
            if kind == _ALIVE:
                _, key, is_alive = item
                if not is_alive:
                    gone = key.rsplit("/", 1)[-1]
                    if key in self._alive_key.values():
                        log.warning("agent %r is gone (trial %d, step %d)", gone, trial, step)
                        waiting.discard(gone)
                        ack_waiting.discard(gone)
                    elif key == self.keys.alive_store:
                        if self.rejoin_timeout <= 0:
                            raise RunAborted(f"the policy store is gone (trial {trial}, step {step})")
                        log.warning(
                            "the policy store is gone (trial %d, step %d); the agents' predicts wait for it",
                            trial,
                            step,
                        )
                continue
            _, agent, msg = item
            self.epsilon[agent] = msg.epsilon
            if msg.done:
                if msg.invalid is not None:
                    self.agent_invalid[agent] = msg.invalid
                if msg.trial == trial:
                    pending.discard(agent)
                    ack_waiting.discard(agent)
                continue
            if msg.trial != trial or msg.step != step or agent not in waiting:
                self.dropped += 1
                log.debug(
                    "late or duplicate action of %r for (%d, %d) dropped at (%d, %d)",
                    agent,
                    msg.trial,
                    msg.step,
                    trial,
                    step,
                )
                continue
            mask = masks[agent]
            if msg.action >= self.n_actions[agent] or not mask[msg.action]:
                log.warning(
                    "invalid action %d of %r at (%d, %d) replaced by the default", msg.action, agent, trial, step
                )
                waiting.discard(agent)
                continue
            actions[agent] = msg.action
            waiting.discard(agent)
        if items:  # received after the last awaited one: for the next collect, in order
            with self._cv:
                self._inbox.extendleft(reversed(items))
        with self._cv:
            self._awaiting = {}
        if masks:
            self.step_latency.append(time.perf_counter() - t0)
        got = len(actions)
        for agent in masks:
            if agent not in actions:
                actions[agent] = self.default_action
                log.debug("no action of %r at (%d, %d): default action %d", agent, trial, step, self.default_action)
        if wait_acks and ack_waiting:
            log.warning("trial %d: no done ack from %s", trial, ", ".join(sorted(ack_waiting)))
        if len(actions) > got:
            log.warning(
                "trial %d step %d: %d action(s) missing, default action played", trial, step, len(actions) - got
            )
        return actions, got

    def node_counts(self) -> dict[str, int]:
        """One get on the store's stats (after the trial's learns, which the store applies in order)."""
        key, store = self.keys.stats, self.keys.alive_store
        for retry in range(STATS_RETRIES + 1):
            seen = self.members.appearances(store)
            for reply in self.session.get(key, timeout=self.stats_timeout):
                if reply.ok is not None:
                    try:
                        stats = Stats.decode(reply.ok.payload, key)
                    except WireError as exc:
                        raise RunAborted(str(exc)) from None
                    self.store_invalid = stats.invalid
                    return dict(stats.fields)
                try:
                    message = ErrorReply.decode(reply.err.payload, key).message
                except WireError as exc:
                    message = str(exc)
                raise RunAborted(f"{key}: the store answered: {message}")
            # no reply at all: no store serves the key; with rejoin_timeout, ask again once it is back
            if (
                self.rejoin_timeout <= 0
                or retry == STATS_RETRIES
                or not self.members.wait_reappeared(store, seen, self.rejoin_timeout, self.stop.event)
            ):
                break
            log.warning("%s: no reply; the policy store is back, asking again", key)
        if self.stop.is_set():
            raise Stopped()
        raise RunAborted(f"{key}: no reply from the policy store within {self.stats_timeout:g} s")

    def summary(self) -> dict[str, Any]:
        lat = np.array(self.step_latency) * 1e3
        wall = getattr(self, "wall_s", self.rows[-1].wall_s if self.rows else 0.0)
        return {
            "trials": len(self.rows),
            "env_steps": self.env_steps,
            "decisions": self.decisions,
            "missing": self.missing,
            "dropped": self.dropped,
            "wall_s": wall,
            "step_p50_ms": float(np.percentile(lat, 50)) if lat.size else 0.0,
            "step_p99_ms": float(np.percentile(lat, 99)) if lat.size else 0.0,
            "env_steps_per_s": self.env_steps / wall if wall > 0 else 0.0,
            "decisions_per_s": self.decisions / wall if wall > 0 else 0.0,
            "voided": len(self.voids),
            "invalid_messages": {
                "world": self.invalid.count,
                "store": self.store_invalid,
                "agents": dict(self.agent_invalid),
            },
        }


def _matches(want: tuple | None, msg: Act) -> bool:
    """Whether `msg` is the awaited action ("act", trial, step) or done ack ("ack", trial)."""
    if want is None:
        return False
    if want[0] == "ack":
        return msg.done and msg.trial == want[1]
    return not msg.done and msg.trial == want[1] and msg.step == want[2]


def check_wire_limits(env: Any) -> None:
    """ValueError unless every agent's state and action count fit the wire's limits (then closes `env`)."""
    try:
        for agent in env.possible_agents:
            dim, n = int(np.prod(env.observation_space(agent).shape)), int(env.action_space(agent).n)
            if dim > MAX_STATE_DIM or n > MAX_ACTIONS:
                raise ValueError(
                    f"agent {agent!r} has a state of {dim} values and {n} actions; the wire carries at "
                    f"most {MAX_STATE_DIM} and {MAX_ACTIONS}"
                )
    finally:
        env.close()


def run(conf: zenoh.Config, args: argparse.Namespace, options: dict[str, Any], stop: StopFlag) -> int:
    """The world process: one session, one seed's trials."""
    with open_session(conf) as session:
        server = WorldServer(
            session,
            Keys(args.run),
            args.domain,
            options,
            args.seed,
            args.trials,
            stop,
            args.action_timeout,
            args.join_timeout,
            args.stats_timeout,
            args.rows,
            args.rejoin_timeout,
            args.resume,
        )
        return server.run()


def build_parser(prog: str = "python -m world_server") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog, description="The world server: runs one domain in lock-step with its agents."
    )
    p.add_argument("--domain", required=True, help=f"one of {', '.join(sorted(DOMAINS))}")
    p.add_argument("--options", default="{}", help="domain options as a JSON object (default {})")
    p.add_argument("--seed", type=int, default=0, help="run seed: trial t plays world trial_seed(seed, t) (default 0)")
    p.add_argument("--trials", type=int, default=DEFAULTS.trials, help=f"trials to play (default {DEFAULTS.trials})")
    add_flag(p, "action_timeout")
    add_flag(p, "join_timeout", help="seconds to wait for the store's and every agent's liveliness token")
    add_flag(p, "stats_timeout")
    p.add_argument("--rows", default=None, metavar="FILE", help="also append every trial row to FILE (JSON lines)")
    add_flag(
        p,
        "rejoin_timeout",
        help=f"seconds to wait, before a trial, for the store and for agents that left; the launcher passes "
        f"{DEFAULTS.supervised_rejoin_timeout:g}",
    )
    p.add_argument(
        "--resume", action="store_true", help="continue after the trials already in the --rows file (a restarted world)"
    )
    add_zenoh_args(p)
    return p


def _prepare(args: argparse.Namespace) -> Callable[[StopFlag], int]:
    """Validate the arguments (ValueError naming the bad one); returns the world's body."""
    Keys(args.run)
    try:
        options = json.loads(args.options)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--options is not valid JSON: {exc}") from None
    if not isinstance(options, dict):
        raise ValueError("--options must be a JSON object")
    check_wire_limits(make(args.domain, **options))
    if not (1 <= args.trials <= MAX_NUMBER and 0 <= args.seed <= MAX_SEED):
        raise ValueError(f"--trials must be in [1, {MAX_NUMBER}] and --seed in [0, {MAX_SEED}]")
    if args.rejoin_timeout < 0:
        raise ValueError(f"--rejoin-timeout must be >= 0, got {args.rejoin_timeout}")
    if args.resume and not args.rows:
        raise ValueError("--resume needs --rows (the rows file to continue after)")
    conf = config_from_args(args)
    return lambda stop: run(conf, args, options, stop)


def main(argv: list[str] | None = None, prog: str = "python -m world_server") -> int:
    return run_service(build_parser(prog), argv, "world", _prepare, log)


if __name__ == "__main__":
    sys.exit(main())
