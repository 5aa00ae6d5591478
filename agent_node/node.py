"""The agent node: one TD-FALCON learner in its own process, observations in, actions out, its field in the
policy store. The entry points are `AgentNode` and `main` (``python -m agent_node``); start-up, the hot path
and rejoining are in docs/distributed.md, "Semantics" ("No thread hand-off on a step's path", "Agents start
and rejoin"), store outages in docs/failures.md."""

from __future__ import annotations

import argparse
import collections
import logging
import sys
import threading
from collections.abc import Callable

import numpy as np
import zenoh

from agent_node.learner import TDFalconLearner, agent_rng
from policy_store.client import RemoteField, RemoteFieldError, fetch_params
from policy_store.params import FieldParams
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
from wire.cli import DEFAULTS, Exit, add_flag, run_service
from wire.invalid import InvalidMessages

log = logging.getLogger("falconet.agent")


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
    ) -> None:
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

    def run(self) -> int:
        k, s, agent = self.keys, self.session, self.agent
        self._obs_key = k.obs(agent)
        subs = [
            s.declare_subscriber(self._obs_key, callback(self._on_obs)),
            s.declare_subscriber(k.control, callback(self._on_control)),
        ]
        self._act_pub = s.declare_publisher(k.act(agent), congestion_control=zenoh.CongestionControl.BLOCK)
        self.field = RemoteField(s, k, agent, None, self.predict_timeout, defer_learns=True, store_wait=self.store_wait)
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
        with self._lock:
            self.params, self._ready = params, True
            self._drain()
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
            for sub in subs:
                sub.undeclare()
            with self._lock:  # from now on callbacks leave the field alone
                if self._exit is None:
                    self._exit = Exit.OK
            self.field.close()  # not under the lock: a callback waiting for it would hold Zenoh's only thread
            log.info(
                "%d trials, %d decisions, %d dropped observations, %d invalid messages",
                self.trials,
                self.decisions,
                self.dropped,
                self.invalid.count,
            )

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
        """Handle backlogged observations until one needs the store (lock held)."""
        while self._backlog and self._ready and not self._in_flight and self._exit is None:
            try:
                self.handle(self._backlog.popleft())
            except Exception as exc:
                self._fail(exc)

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
        field = self._remote()
        if obs.done:
            if self._trial == obs.trial:
                assert obs.terminal is not None  # the codec requires it of a done observation
                learner.finish(obs.terminal)
                self.trials += 1
            self._trial = None
            field.flush()  # before the ack: the world's stats query after the trial must see these learns
            self._act_pub.put(
                Act(obs.trial, obs.step, None, learner.epsilon, done=True, invalid=self.invalid.count).encode()
            )
            return
        self._in_flight = True
        field.predict_async(obs.state, lambda q: self._decide(obs, q), self._on_predict_error)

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
            learner, prefetched = self.learner, self._prefetched
            assert learner is not None and prefetched is not None  # handle() made them before the predict
            prefetched.answer = (obs.state, q)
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
                self._act_pub.put(Act(obs.trial, obs.step, action, learner.epsilon).encode())
            except Exception as exc:
                self._fail(exc)
                return
            self._drain()

    def _remote(self) -> RemoteField:
        assert self.field is not None, "run() makes the RemoteField before any observation is handled"
        return self.field

    def _learner(self, obs: Obs) -> TDFalconLearner:
        if self.learner is None:
            assert self._prefetched is not None and self.params is not None  # run() before observations are handled
            self._remote().n_actions = obs.n_actions
            # restarted or late: recompute the state (docs/distributed.md, "Agents start and rejoin")
            joining = obs.trial > 1 or obs.step > 0
            rng = rejoin_rng(obs.seed, obs.index, obs.trial) if joining else agent_rng(obs.seed, obs.index)
            self.learner = TDFalconLearner(self._prefetched, obs.n_actions, self.params, rng)
            if joining:
                self.learner.epsilon = scheduled_epsilon(self.params, obs.trial - 1)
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


def rejoin_rng(seed: int, index: int, trial: int) -> np.random.Generator:
    """The exploration RNG of an agent (re)joining at `trial`: child `trial` of agent_rng(seed, index)'s seed
    sequence (reproducible, and distinct from the stream a fault-free run uses)."""
    parent = agent_rng(seed, index).bit_generator.seed_seq
    assert isinstance(parent, np.random.SeedSequence)
    return np.random.default_rng(np.random.SeedSequence(parent.entropy, spawn_key=(*parent.spawn_key, trial)))


def scheduled_epsilon(params: FieldParams, finished: int) -> float:
    """Epsilon after `finished` end-of-trial decays (FieldParams' schedule, as TDFalconLearner.finish applies it)."""
    return max(params.epsilon_start - finished * params.epsilon_decay, params.epsilon_min)


def run(conf: zenoh.Config, args: argparse.Namespace, stop: StopFlag) -> int:
    """The agent process: one session, one agent."""
    with open_session(conf) as session:
        return AgentNode(
            session, Keys(args.run), args.id, stop, args.join_timeout, args.predict_timeout, args.store_wait
        ).run()


def build_parser(prog: str = "python -m agent_node") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="One TD-FALCON agent: observations in, actions out.")
    p.add_argument("--id", required=True, help="the agent id (one of the world's possible_agents)")
    add_flag(p, "join_timeout", help="seconds to wait for the policy store's liveliness token")
    add_flag(p, "predict_timeout")
    add_flag(
        p,
        "store_wait",
        help=f"seconds a predict that found no store waits for it to come back, then is sent again; 0: the "
        f"agent exits 1 at once; the launcher passes {DEFAULTS.supervised_store_wait:g}",
    )
    add_zenoh_args(p)
    return p


def _prepare(args: argparse.Namespace) -> Callable[[StopFlag], int]:
    """Validate the arguments (ValueError naming the bad one); returns the agent's body."""
    check_name("agent id", args.id)
    Keys(args.run)
    if args.store_wait < 0:
        raise ValueError(f"--store-wait must be >= 0, got {args.store_wait}")
    conf = config_from_args(args)
    return lambda stop: run(conf, args, stop)


def main(argv: list[str] | None = None, prog: str = "python -m agent_node") -> int:
    return run_service(build_parser(prog), argv, lambda args: f"agent {args.id}", _prepare, log)


if __name__ == "__main__":
    sys.exit(main())
