"""The agent node: one TD-FALCON learner in its own process, observations in, actions out; it predicts with
its own replica of its field (policy "replica") or asks the policy store (policy "central"). The entry points
are `AgentNode` and `main` (``python -m agent_node``); start-up, the hot path and rejoining are in
docs/distributed.md, "Semantics" and "Replicas", store outages in docs/failures.md."""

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

import numpy as np
import zenoh

from agent_node.learner import TDFalconLearner, agent_rng
from policy_store.client import RemoteField, RemoteFieldError, fetch_params
from policy_store.params import FieldParams
from policy_store.replica import Replica, lag_summary
from wire import (
    Act,
    Control,
    Keys,
    Membership,
    Obs,
    StopFlag,
    WireError,
    add_zenoh_args,
    callback,
    check_name,
    config_from_args,
    open_session,
    payload_bytes,
)
from wire.cli import DEFAULTS, POLICIES, Exit, add_flag, add_policy_flag, run_service
from wire.invalid import InvalidMessages

log = logging.getLogger("falconet.agent")

WAIT_RESYNC = 1.0  # seconds an observation waits for the replica before the learns are sent again
WAIT_CHECK = 0.25  # seconds between the watchdog's looks at a wait in progress
WAIT_UNIT = 1e-5  # seconds: the resolution of the wait histogram


class _PrefetchedField:
    """The field the learner sees for one decision: `predict` returns the Q values the node prefetched from
    the store for that state (the learner predicts exactly once per start/step), `learn` goes to the
    RemoteField (deferred: it travels with the next predict request)."""

    def __init__(self, remote: RemoteField) -> None:
        self.remote = remote
        self.answer: tuple[np.ndarray, np.ndarray] | None = None  # (state, q)

    def predict(self, state: np.ndarray) -> np.ndarray:
        answer, self.answer = self.answer, None
        if answer is None or answer[0] is not state:
            raise RuntimeError("the learner asked for a prediction the agent node did not fetch")
        return answer[1]

    def learn(self, state: np.ndarray, action: int, q: float) -> None:
        self.remote.learn(state, action, q)


class AgentNode:
    """One agent of a run on an open session (docs/distributed.md, "Agents start and rejoin")."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        agent: str,
        stop: StopFlag,
        join_timeout: float = DEFAULTS.join_timeout,
        predict_timeout: float = DEFAULTS.predict_timeout,
        store_wait: float = DEFAULTS.store_wait,
        policy: str = DEFAULTS.policy,
        max_lag: int = DEFAULTS.max_lag,
        stats_file: str | Path | None = None,
    ) -> None:
        if policy not in POLICIES:
            raise ValueError(f"--policy must be one of {', '.join(POLICIES)}, got {policy!r}")
        if isinstance(max_lag, bool) or not isinstance(max_lag, int) or max_lag < 0:
            raise ValueError(f"--max-lag must be an integer >= 0, got {max_lag!r}")
        self.policy, self.max_lag = policy, max_lag
        self.stats_file = Path(stats_file) if stats_file else None
        self.replica: Replica | None = None
        self._store_up = False
        self._store_seen = 0  # appearances of the store's token
        self._wait_start: float | None = None  # when the observation in front began to wait for the replica
        self._watchdog: threading.Thread | None = None  # resynchronises after a long wait; started by the first
        self._done_ack: bytes | None = None  # a trial's done ack held until the store has applied its learns
        self.lags: collections.Counter[int] = collections.Counter()  # own learns not reflected, per predict
        self.waits: collections.Counter[int] = collections.Counter()  # wait durations in WAIT_UNITs
        self.outage_decisions = 0  # decisions over the bound while the store was gone
        self.session, self.keys, self.agent, self.stop = session, keys, agent, stop
        self.join_timeout, self.predict_timeout, self.store_wait = join_timeout, predict_timeout, store_wait
        self.learner: TDFalconLearner | None = None
        self.field: RemoteField | None = None
        self._prefetched: _PrefetchedField | None = None
        self.params: FieldParams | None = None  # from the store
        self.seed: int | None = None
        self._last: tuple[int, int] | None = None
        self._trial: int | None = None  # the trial in progress (between start and finish)
        self.decisions = self.trials = self.dropped = 0
        self.invalid = InvalidMessages(log)  # observations and control messages rejected by the codec
        self._lock = threading.RLock()  # the learner's state; RLock: an error may be reported inside a call
        self._backlog: collections.deque[Obs] = collections.deque()
        self._in_flight = False  # a predict is out; later observations wait in the backlog
        self._ready = False  # observations before the learner's params are known wait too
        self._exit: int | None = None
        self._synced = threading.Event()  # the replica has its first snapshot (or the agent stops)

    def run(self) -> int:
        k, s, agent = self.keys, self.session, self.agent
        self._obs_key = k.obs(agent)
        subs = [
            s.declare_subscriber(self._obs_key, callback(self._on_obs)),
            s.declare_subscriber(k.control, callback(self._on_control)),
        ]
        self._act_pub = s.declare_publisher(k.act(agent), congestion_control=zenoh.CongestionControl.BLOCK)
        if self.policy == "central":
            self.field = RemoteField(
                s, k, agent, None, self.predict_timeout, defer_learns=True, store_wait=self.store_wait
            )
            self._prefetched = _PrefetchedField(self.field)
        world = Membership(s, k.alive_world, self._on_world)
        members = Membership(s, k.alive_store)
        self.stop.on_set(members.wake)
        try:
            if members.wait_for([k.alive_store], self.join_timeout, self.stop.event):
                if self.stop.is_set():
                    return Exit.OK
                log.error("the policy store never came (waited %g s for %s)", self.join_timeout, k.alive_store)
                return Exit.NEVER_CAME
            field_name, params = fetch_params(s, k, agent, self.predict_timeout)
            log.info("agent %r on field %r of run %r", agent, field_name, k.run)
        except RemoteFieldError as exc:
            log.error("cannot get this agent's field from the store: %s", exc)
            return Exit.FAILED
        finally:
            members.close()
        store = None
        if self.policy == "replica":  # declared without the lock: their callbacks take it
            replica = Replica(
                s, k, agent, field_name, params, self._lock, self._on_replica, self.invalid, self.predict_timeout
            )
            store = Membership(s, k.alive_store, self._on_store)
        with self._lock:
            if store is not None:
                self.replica = replica
                replica.resync()  # the bootstrap: a snapshot, then the deltas after it
            self.params, self._ready = params, True
            self._drain()
        self.stop.on_set(self._synced.set)
        if store is not None and not (self._synced.wait(self.join_timeout) or self.stop.is_set()):
            log.error("no snapshot of field %r came within %g s", field_name, self.join_timeout)
            store.close()
            replica.close()
            return Exit.FAILED
        token = s.liveliness().declare_token(k.alive_agent(agent))
        try:
            self.stop.wait(None)
            with self._lock:
                code = Exit.OK if self._exit is None else self._exit
                self._exit = code  # callbacks from now on do nothing
            if code == Exit.OK and not self.stop.reason.startswith("control"):
                log.info("stopped (%s)", self.stop.reason)
            return code
        finally:
            token.undeclare()
            world.close()
            if store is not None:
                store.close()
            for sub in subs:
                sub.undeclare()
            with self._lock:  # from now on callbacks leave the field alone
                if self._exit is None:
                    self._exit = Exit.OK
            # not under the lock: a callback waiting for it would hold Zenoh's only thread
            if self.field is not None:
                self.field.close()
            if self.replica is not None:
                self.replica.close()
            log.info(
                "%d trials, %d decisions, %d dropped observations, %d invalid messages",
                self.trials,
                self.decisions,
                self.dropped,
                self.invalid.count,
            )
            if self.replica is not None:
                self._report()

    def _finish(self, code: int, reason: str) -> None:
        """End the agent with exit status `code` (the first call wins)."""
        with self._lock:
            if self._exit is None:
                self._exit = code
        self.stop.set(reason)

    # ------------------------------------------------------------------ callbacks (Zenoh's network thread)

    def _on_world(self, _key: str, alive: bool) -> None:
        """The world's token came (back): its next (trial, step) may be lower than the last one handled."""
        if alive:
            with self._lock:
                if self._last is not None:
                    log.info("the world is (back) up; the duplicate filter restarts after %s", self._last)
                self._last = None

    def _on_replica(self) -> None:
        """A delta or snapshot was applied (lock held): observations that waited for it may go on."""
        if self.replica is not None and self.replica.synced:
            self._synced.set()
        self._drain()

    def _on_store(self, _key: str, alive: bool) -> None:
        """The store's token came or went: while it is gone the replica decides alone (docs/failures.md); when
        it is back, a snapshot shows what it has and the learns it lacks go again."""
        with self._lock:
            self._store_up = alive
            if alive:
                self._store_seen += 1
                if self._store_seen > 1 and self.replica is not None:
                    log.info("the policy store is back; resynchronising the replica")
                    self.replica.resync()
            else:
                log.warning(
                    "the policy store is gone; deciding on the replica until it is back (up to %g s)", self.store_wait
                )
                timer = threading.Timer(self.store_wait, self._store_gone, (self._store_seen,))
                timer.daemon = True
                timer.start()
            self._drain()

    def _store_gone(self, seen: int) -> None:
        """The store has not come back within store_wait: the agent fails as a central one would."""
        with self._lock:
            if self._store_up or self._store_seen != seen or self._exit is not None:
                return
        log.error("no policy store answered: it has been gone for %g s (--store-wait)", self.store_wait)
        self._finish(Exit.FAILED, "the policy store stopped answering")

    def _on_control(self, sample: zenoh.Sample) -> None:
        try:
            msg = Control.decode(payload_bytes(sample.payload), self.keys.control)
        except WireError as exc:
            self.invalid.record("control message", self.keys.control, exc)
            return
        if msg.command == "abort":
            log.warning("the world aborted the run: %s", msg.reason)
        else:
            log.info("the run is done")
        self._finish(Exit.OK, f"control {msg.command}")

    def _on_obs(self, sample: zenoh.Sample) -> None:
        try:
            obs = Obs.decode(payload_bytes(sample.payload), self._obs_key)
        except WireError as exc:
            self.invalid.record("observation", self._obs_key, exc)
            return
        with self._lock:
            if self._exit is not None:
                return
            self._backlog.append(obs)
            self._drain()

    def _drain(self) -> None:
        """Handle backlogged observations until one needs the store or waits for the replica (lock held)."""
        replica = self.replica
        if self._done_ack is not None:
            if self._ack_waits(replica):
                return
            self._end_wait(record=False)  # the histogram is of predicts' waits
            self._act_pub.put(self._done_ack)
            self._done_ack = None
        while self._backlog and self._ready and not self._in_flight and self._exit is None and self._done_ack is None:
            if replica is not None and self._waits(replica, self._backlog[0]):
                return
            try:
                self.handle(self._backlog.popleft())
            except Exception as exc:
                self._fail(exc)

    def _waits(self, replica: Replica, obs: Obs) -> bool:
        """Whether `obs` must wait for the replica: it has no base yet, or more than max_lag of this agent's
        learns are not in it while the store is up (docs/distributed.md, "Replicas")."""
        if obs.done or (self._last is not None and (obs.trial, obs.step) <= self._last):
            return False
        if replica.synced and (replica.lag <= self.max_lag or not self._store_up):
            return False
        self._begin_wait()
        return True

    def _ack_waits(self, replica: Replica | None) -> bool:
        """Whether a trial's done ack must wait: some of this agent's learns are not in its replica yet while the
        store is up."""
        return replica is not None and replica.lag > 0 and self._store_up

    def _begin_wait(self) -> None:
        """Start timing a wait for the replica; the watchdog resynchronises after WAIT_RESYNC seconds of it."""
        if self._wait_start is None:
            self._wait_start = time.monotonic()
            if self._watchdog is None:
                self._watchdog = threading.Thread(target=self._watch_waits, name="wait-watchdog", daemon=True)
                self._watchdog.start()

    def _end_wait(self, record: bool = True) -> None:
        """End the wait in progress, if any; `record`: count it in the histogram of predicts' waits."""
        if self._wait_start is not None:
            if record:
                self.waits[round((time.monotonic() - self._wait_start) / WAIT_UNIT)] += 1
            self._wait_start = None

    def _watch_waits(self) -> None:
        """The watchdog thread: an observation that has waited WAIT_RESYNC seconds for the replica means learns
        may be lost, so the replica resynchronises (once per wait)."""
        resynced: float | None = None
        while not self.stop.wait(WAIT_CHECK):
            with self._lock:
                since = self._wait_start
                if self._exit is not None:
                    return
                if since is None or since == resynced or time.monotonic() - since < WAIT_RESYNC:
                    continue
                if self.replica is not None:
                    log.info("waited %g s for the replica (lag %d); resynchronising", WAIT_RESYNC, self.replica.lag)
                    self.replica.resync()
                resynced = since

    def _fail(self, exc: Exception) -> None:
        if isinstance(exc, RemoteFieldError):
            log.error("%s", exc)
            self._finish(Exit.FAILED, "the policy store stopped answering")
        else:
            log.error("agent failed: %s: %s", type(exc).__name__, exc, exc_info=exc)
            self._finish(Exit.FAILED, f"error: {exc}")

    def handle(self, obs: Obs) -> None:
        """Start on one observation: a done ack at once, or a predict whose reply makes the action (lock held)."""
        pos = (obs.trial, obs.step)
        if self._last is not None and pos <= self._last:
            self.dropped += 1
            log.debug("late or duplicate observation %s dropped (last %s)", pos, self._last)
            return
        self._last = pos
        learner = self._learner(obs)
        replica = self.replica
        if obs.done:
            if self._trial == obs.trial:
                assert obs.terminal is not None  # the codec requires it of a done observation
                learner.finish(obs.terminal)
                self.trials += 1
            self._trial = None
            # before the ack: the world's stats query after the trial must see these learns (the ack waits for them)
            if replica is not None:
                replica.flush(obs.trial, obs.step, urgent=True, last=True)
            else:
                self._remote().flush()
            ack = Act(obs.trial, obs.step, None, learner.epsilon, done=True, invalid=self.invalid.count).encode()
            if self._ack_waits(replica):
                # the learns may reach the store by another link than the ack's (peers): _drain sends the ack
                # once the replica shows them applied
                self._done_ack = ack
                self._begin_wait()
                return
            self._act_pub.put(ack)
            return
        if replica is not None:
            self._decide_on_replica(replica, obs)
            return
        self._in_flight = True
        self._remote().predict_async(obs.state, lambda q: self._decide(obs, q), self._on_predict_error)

    def _decide_on_replica(self, replica: Replica, obs: Obs) -> None:
        """Decide with the replica at once (lock held; _waits said it may); the step's learns go with the action."""
        self._end_wait()
        lag = replica.lag
        self.lags[lag] += 1
        if lag > self.max_lag:
            self.outage_decisions += 1
        replica.ensure(obs.state_dim, obs.n_actions)
        self._act(obs)

    def _on_predict_error(self, exc: RemoteFieldError) -> None:
        with self._lock:
            self._in_flight = False
            if self._exit is None:
                self._fail(exc)

    def _decide(self, obs: Obs, q: np.ndarray) -> None:
        """The store's Q values for obs.state are in: the learner decides; the action goes out."""
        with self._lock:
            self._in_flight = False
            if self._exit is not None:
                return
            prefetched = self._prefetched
            assert prefetched is not None  # run() made it before the predict
            prefetched.answer = (obs.state, q)
            if self._act(obs):
                self._drain()

    def _act(self, obs: Obs) -> bool:
        """The learner decides on obs (its field answers the one predict) and the action goes out; False if that
        failed (the agent then ends)."""
        learner = self.learner
        assert learner is not None  # handle() made it
        try:
            if obs.step == 0 or self._trial != obs.trial:
                if self._trial is not None and self._trial != obs.trial:
                    log.warning(
                        "trial %d never finished (voided by the world); trial %d begins", self._trial, obs.trial
                    )
                action = learner.start(obs.state, obs.mask)
                self._trial = obs.trial
            else:
                action = learner.step(0.0 if obs.reward is None else obs.reward, obs.state, obs.mask)
            self.decisions += 1
            replica = self.replica
            if replica is not None:
                # before the action, so the step's learns of the whole team reach the store before the next
                # step's: it publishes them as one delta. The next observation waits for these learns only if
                # they alone exceed the bound (the store publishes a source's earlier learns when its next come)
                replica.flush(obs.trial, obs.step, urgent=replica.unsent > self.max_lag)
            self._act_pub.put(Act(obs.trial, obs.step, action, learner.epsilon).encode())
        except Exception as exc:
            self._fail(exc)
            return False
        return True

    def _remote(self) -> RemoteField:
        assert self.field is not None, "run() makes the RemoteField before any observation is handled"
        return self.field

    def _learner(self, obs: Obs) -> TDFalconLearner:
        if self.learner is None:
            assert self.params is not None  # run() before observations are handled
            field: Replica | _PrefetchedField
            if self.replica is not None:
                self.replica.ensure(obs.state_dim, obs.n_actions)
                field = self.replica
            else:
                assert self._prefetched is not None
                self._remote().n_actions = obs.n_actions
                field = self._prefetched
            # restarted or late: recompute the state (docs/distributed.md, "Agents start and rejoin")
            joining = obs.trial > 1 or obs.step > 0
            rng = rejoin_rng(obs.seed, obs.index, obs.trial) if joining else agent_rng(obs.seed, obs.index)
            self.learner = TDFalconLearner(field, obs.n_actions, self.params, rng)
            if joining:
                self.learner.skip_to(obs.trial - 1)
            self.seed = obs.seed
            log.info(
                "learner: seed %d, index %d, state_dim %d, %d actions%s",
                obs.seed,
                obs.index,
                obs.state_dim,
                obs.n_actions,
                f"; joined at trial {obs.trial} step {obs.step}, epsilon {self.learner.epsilon:.4f} from the schedule"
                if joining
                else "",
            )
        elif obs.seed != self.seed:
            log.warning("observation of seed %d, but this learner was seeded for seed %d", obs.seed, self.seed)
        return self.learner

    def report(self) -> dict:
        """The replica figures of this process: lag at predict time, waits, outages, deltas, snapshots."""
        replica = self.replica
        assert replica is not None
        return {
            "agent": self.agent,
            "source": replica.source,
            "max_lag": self.max_lag,
            "decisions": self.decisions,
            "learns": replica.numbered,
            "lag": {str(k): v for k, v in sorted(self.lags.items())},
            "waits": {str(k): v for k, v in sorted(self.waits.items())},
            "wait_unit_s": WAIT_UNIT,
            "outage_decisions": self.outage_decisions,
            "deltas": replica.deltas,
            "snapshots": replica.snapshots,
            "gaps": replica.gaps,
            "resent": replica.resent,
        }

    def _report(self) -> None:
        """Log the replica figures and append them as one JSON line to the stats file, if any."""
        with self._lock:
            figures = self.report()
        lag = lag_summary(figures["lag"])
        log.info(
            "replica: lag at predict p50 %s p99 %s max %s; %d waits; %d decisions over the bound during outages; "
            "%d deltas, %d snapshots, %d learns sent again",
            lag["p50"],
            lag["p99"],
            lag["max"],
            sum(self.waits.values()),
            self.outage_decisions,
            figures["deltas"],
            figures["snapshots"],
            figures["resent"],
        )
        if self.stats_file is not None:
            try:
                with open(self.stats_file, "a") as fh:
                    fh.write(json.dumps(figures) + "\n")
            except OSError as exc:
                log.warning("cannot write the stats file %s: %s", self.stats_file, exc)


def rejoin_rng(seed: int, index: int, trial: int) -> np.random.Generator:
    """The exploration RNG of an agent (re)joining at `trial`: child `trial` of agent_rng(seed, index)'s seed
    sequence (reproducible, and distinct from the stream a fault-free run uses)."""
    parent = agent_rng(seed, index).bit_generator.seed_seq
    assert isinstance(parent, np.random.SeedSequence)
    return np.random.default_rng(np.random.SeedSequence(parent.entropy, spawn_key=(*parent.spawn_key, trial)))


def run(conf: zenoh.Config, args: argparse.Namespace, stop: StopFlag) -> int:
    """The agent process: one session, one agent."""
    with open_session(conf) as session:
        return AgentNode(
            session,
            Keys(args.run),
            args.id,
            stop,
            args.join_timeout,
            args.predict_timeout,
            args.store_wait,
            args.policy,
            args.max_lag,
            args.stats_file,
        ).run()


def build_parser(prog: str = "python -m agent_node") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="One TD-FALCON agent: observations in, actions out.")
    p.add_argument("--id", required=True, help="the agent id (one of the world's possible_agents)")
    add_flag(p, "join_timeout", help="seconds to wait for the policy store's liveliness token")
    add_flag(p, "predict_timeout")
    add_flag(
        p,
        "store_wait",
        help=f"seconds a predict that found no store waits for it to come back, then is sent again (replica: "
        f"how long the agent decides alone while the store is gone); 0: the agent exits 1 at once; the "
        f"launcher passes {DEFAULTS.supervised_store_wait:g}",
    )
    add_policy_flag(
        p,
        "replica: predict with this process's replica of the field, learns go to the store; central: every "
        "predict asks the store",
    )
    add_flag(p, "max_lag")
    p.add_argument(
        "--stats-file",
        default=None,
        metavar="FILE",
        help="replica: append this process's lag and wait figures to FILE as one JSON line at exit",
    )
    add_zenoh_args(p)
    return p


def _prepare(args: argparse.Namespace) -> Callable[[StopFlag], int]:
    """Validate the arguments (ValueError naming the bad one); returns the agent's body."""
    check_name("agent id", args.id)
    Keys(args.run)
    if args.store_wait < 0:
        raise ValueError(f"--store-wait must be >= 0, got {args.store_wait}")
    if args.max_lag < 0:
        raise ValueError(f"--max-lag must be >= 0, got {args.max_lag}")
    conf = config_from_args(args)
    return lambda stop: run(conf, args, stop)


def main(argv: list[str] | None = None, prog: str = "python -m agent_node") -> int:
    return run_service(build_parser(prog), argv, lambda args: f"agent {args.id}", _prepare, log)


if __name__ == "__main__":
    sys.exit(main())
