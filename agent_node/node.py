"""The agent node: one TD-FALCON learner in its own process, observations in, actions out (SPEC §4).

Start-up: subscribe to ``obs/<agent>`` and ``control``, wait for the store's liveliness token, fetch the
agent's field name and FieldParams from ``store/info/<agent>``, then declare ``alive/agent/<agent>`` (the
world starts when every agent's token is up).

Per observation (the callback only enqueues; the main thread does the rest): the first observation of a
trial calls `start`, later ones `step(reward, ...)`, a done observation `finish(terminal)`; each answer goes to
``act/<agent>`` with the observation's (trial, step) and the learner's epsilon (a done observation gets a
done ack). The learner is the in-process one, TDFalconLearner, on a RemoteField, seeded with
`agent_rng(seed, index)` from the seed and index the world puts in every observation, so a distributed run
makes the same choices as an in-process one. Observations at or before the last (trial, step) handled are
duplicates or late and are dropped. The learn of a step is put right after its action (RemoteField with
defer_learns), off the world's critical path and still before the next predict on the same link; on a done
observation it goes before the ack, so the world's stats query after the trial counts it.

Exit 0 on the control message (done or abort) or SIGTERM/SIGINT; 1 when the store stops answering; 3 when
the store never came.
"""

from __future__ import annotations

import argparse
import logging
import queue
import sys

import zenoh

from agent_node.learner import TDFalconLearner, agent_rng
from policy_store.client import RemoteField, RemoteFieldError, fetch_params
from wire import (Act, Control, Keys, Membership, Obs, StopFlag, WireError, add_zenoh_args, callback,
                  check_name, config_from_args, install_signal_handlers, open_session, payload_bytes,
                  setup_logging, watch_parent)

log = logging.getLogger("falconet.agent")

_OBS, _CONTROL, _STOP = range(3)
EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_JOIN = 0, 1, 2, 3


class AgentNode:
    """One agent of a run on an open session (module docstring)."""

    def __init__(self, session: zenoh.Session, keys: Keys, agent: str, stop: StopFlag,
                 join_timeout: float = 60.0, predict_timeout: float = 10.0) -> None:
        self.session, self.keys, self.agent, self.stop = session, keys, agent, stop
        self.join_timeout, self.predict_timeout = join_timeout, predict_timeout
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self.learner: TDFalconLearner | None = None
        self.field: RemoteField | None = None
        self.params = None   # FieldParams, from the store
        self.seed: int | None = None
        self._last: tuple[int, int] | None = None
        self._trial: int | None = None   # the trial in progress (between start and finish)
        self.decisions = self.trials = self.dropped = 0

    def run(self) -> int:
        k, s, agent = self.keys, self.session, self.agent
        obs_key = k.obs(agent)
        self.stop.on_set(lambda: self._queue.put((_STOP,)))
        subs = [s.declare_subscriber(obs_key, callback(
                    lambda smp: self._queue.put((_OBS, payload_bytes(smp.payload))))),
                s.declare_subscriber(k.control, callback(
                    lambda smp: self._queue.put((_CONTROL, payload_bytes(smp.payload)))))]
        self._act_pub = s.declare_publisher(k.act(agent), congestion_control=zenoh.CongestionControl.BLOCK)
        members = Membership(s, k.alive_store)
        self.stop.on_set(members.wake)
        try:
            if members.wait_for([k.alive_store], self.join_timeout, self.stop.event):
                if self.stop.is_set():
                    return EXIT_OK
                log.error("the policy store never came (waited %g s for %s)", self.join_timeout, k.alive_store)
                return EXIT_JOIN
            field_name, self.params = fetch_params(s, k, agent, self.predict_timeout)
            log.info("agent %r on field %r of run %r", agent, field_name, k.run)
        except RemoteFieldError as exc:
            log.error("cannot get this agent's field from the store: %s", exc)
            return EXIT_ERROR
        finally:
            members.close()
        token = s.liveliness().declare_token(k.alive_agent(agent))
        try:
            return self._loop(obs_key)
        except RemoteFieldError as exc:
            log.error("%s", exc)
            return EXIT_ERROR
        finally:
            token.undeclare()
            for sub in subs:
                sub.undeclare()
            if self.field is not None:
                self.field.close()
            log.info("%d trials, %d decisions, %d dropped observations", self.trials, self.decisions, self.dropped)

    def _loop(self, obs_key: str) -> int:
        while True:
            item = self._queue.get()
            kind = item[0]
            if kind == _STOP:
                log.info("stopped (%s)", self.stop.reason)
                return EXIT_OK
            if kind == _CONTROL:
                try:
                    msg = Control.decode(item[1], self.keys.control)
                except WireError as exc:
                    log.warning("control message dropped: %s", exc)
                    continue
                if msg.command == "abort":
                    log.warning("the world aborted the run: %s", msg.reason)
                else:
                    log.info("the run is done")
                return EXIT_OK
            try:
                obs = Obs.decode(item[1], obs_key)
            except WireError as exc:
                log.warning("observation dropped: %s", exc)
                continue
            self.handle(obs)

    def handle(self, obs: Obs) -> None:
        """Turn one observation into an action (or a done ack) on act/<agent>."""
        pos = (obs.trial, obs.step)
        if self._last is not None and pos <= self._last:
            self.dropped += 1
            log.debug("late or duplicate observation %s dropped (last %s)", pos, self._last)
            return
        self._last = pos
        learner = self._learner(obs)
        if obs.done:
            if self._trial == obs.trial:
                learner.finish(obs.terminal)
                self.trials += 1
            self._trial = None
            self.field.flush()   # before the ack: the world's stats query after the trial must see this learn
            self._act_pub.put(Act(obs.trial, obs.step, None, learner.epsilon, done=True).encode())
            return
        if obs.step == 0 or self._trial != obs.trial:
            if self._trial is not None and self._trial != obs.trial:
                log.warning("trial %d never finished; trial %d begins", self._trial, obs.trial)
            action = learner.start(obs.state, obs.mask)
            self._trial = obs.trial
        else:
            action = learner.step(0.0 if obs.reward is None else obs.reward, obs.state, obs.mask)
        self.decisions += 1
        self._act_pub.put(Act(obs.trial, obs.step, action, learner.epsilon).encode())
        self.field.flush()   # the learn of the previous step goes after the action, off the world's critical path

    def _learner(self, obs: Obs) -> TDFalconLearner:
        if self.learner is None:
            self.field = RemoteField(self.session, self.keys, self.agent, obs.n_actions, self.predict_timeout,
                                     defer_learns=True)
            self.learner = TDFalconLearner(self.field, obs.n_actions, self.params, agent_rng(obs.seed, obs.index))
            self.seed = obs.seed
            log.info("learner: seed %d, index %d, state_dim %d, %d actions", obs.seed, obs.index, obs.state_dim,
                     obs.n_actions)
        elif obs.seed != self.seed:
            log.warning("observation of seed %d, but this learner was seeded for seed %d", obs.seed, self.seed)
        return self.learner


def run(conf: zenoh.Config, args: argparse.Namespace, stop: StopFlag) -> int:
    """The agent process: one session, one agent."""
    with open_session(conf) as session:
        return AgentNode(session, Keys(args.run), args.id, stop, args.join_timeout, args.predict_timeout).run()


def add_agent_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", required=True, help="the agent id (one of the world's possible_agents)")
    p.add_argument("--join-timeout", type=float, default=60.0,
                   help="seconds to wait for the policy store's liveliness token (default 60)")
    p.add_argument("--predict-timeout", type=float, default=10.0,
                   help="seconds a predict waits for the store (default 10)")
    add_zenoh_args(p)


def main(argv: list[str] | None = None, prog: str = "python -m agent_node") -> int:
    p = argparse.ArgumentParser(prog=prog, description="One TD-FALCON agent: observations in, actions out.")
    add_agent_args(p)
    args = p.parse_args(argv)
    setup_logging(args.log_level, f"agent {args.id}")
    try:
        check_name("agent id", args.id)
        Keys(args.run)
        conf = config_from_args(args)
    except ValueError as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    stop = StopFlag()
    install_signal_handlers(stop)
    watch_parent(args.exit_with_parent, stop)
    try:
        return run(conf, args, stop)
    except Exception as exc:
        log.error("%s", exc)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
