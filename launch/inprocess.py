"""The in-process runner: one domain, its learners and their local fields in one process, no bus.

It uses the same pure pieces as the distributed system (domains, CognitiveField, TDFalconLearner, the policy
mapping and the trial seeds), so the two modes cannot drift apart. With checkpointing (launch/checkpoint.py)
a seed saves its state at trial boundaries and a resumed run continues exactly where it stopped.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

from agent_node.learner import TDFalconLearner, agent_rng
from launch.checkpoint import (
    CheckpointError,
    Checkpointing,
    SeedCheckpoint,
    SeedState,
    check_resume,
    seed_dir,
    start_run,
)
from launch.config import RunConfig
from launch.live.hub import LiveHub
from launch.results import WINDOW, Progress, SeedResult, TrialsCsvRow, outcome_label
from launch.tools.replay import recording
from policy_store.field import CognitiveField
from policy_store.mapping import policy_mapping
from world_server.domains import make, score, trial_seed


@dataclass
class Team:
    """The learners of one seed's run and the fields they map onto."""

    learners: dict[str, TDFalconLearner]
    fields: dict[str, CognitiveField]
    field_of: dict[str, str]
    """The field each agent maps onto."""
    visited: dict[str, set[tuple[bytes, int]]] | None = None
    """Per field, the distinct (state, action) pairs its agents chose, when counted (run_seed counts them)."""

    def node_counts(self) -> dict[str, int]:
        return {name: f.n_nodes for name, f in self.fields.items()}

    def epsilon(self) -> float:
        """The learners' mean epsilon, summed in agent order (as numpy sums fewer than eight values)."""
        total = 0.0
        for learner in self.learners.values():
            total += learner.epsilon
        return total / len(self.learners)


def build_team(config: RunConfig, env, seed: int, restored: dict[str, CognitiveField] | None = None) -> Team:
    """One learner per agent of the world, each on the field its policy mapping names: the field of that name
    in `restored` (a checkpoint's), else a new one."""
    params = config.params
    mapping = policy_mapping(env.possible_agents, config.sharing)
    restored = restored or {}
    fields: dict[str, CognitiveField] = {}
    learners: dict[str, TDFalconLearner] = {}
    for index, agent in enumerate(env.possible_agents):
        state_dim = env.observation_space(agent).shape[0]
        n_actions = int(env.action_space(agent).n)
        name = mapping[agent]
        if name not in fields:
            fields[name] = restored[name] if name in restored else CognitiveField(state_dim, n_actions, params)
        if (fields[name].state_dim, fields[name].n_actions) != (state_dim, n_actions):
            raise ValueError(
                f"field {name!r} has state_dim {fields[name].state_dim} and n_actions "
                f"{fields[name].n_actions}; agent {agent!r} needs {state_dim} and {n_actions}"
            )
        learners[agent] = TDFalconLearner(fields[name], n_actions, params, agent_rng(seed, index))
    return Team(learners, fields, mapping)


def play_trial(env, team: Team, world_seed: int, frames: list[str] | None = None) -> tuple[float, int, int]:
    """Play one trial to its end. Returns (success fraction over agents, env steps, agent decisions).

    With `frames` given, the world's text picture before the first step and after every step is appended.
    """
    learners, step = team.learners, env.step
    obs, infos = env.reset(seed=world_seed)
    if frames is not None:
        frames.append(env.text())
    actions = {a: learners[a].start(obs[a], infos[a]["action_mask"]) for a in env.agents}
    visited = team.visited
    seen = None if visited is None else {a: visited[team.field_of[a]].add for a in learners}  # per agent
    decisions, steps, outcomes = len(actions), 0, []
    while actions:
        if seen is not None:
            for agent, action in actions.items():
                seen[agent]((obs[agent].tobytes(), action))
        obs, rewards, terminations, truncations, infos = step(actions)
        steps += 1
        if frames is not None:
            frames.append(env.text())
        actions = {}
        for agent, reward in rewards.items():
            if terminations[agent] or truncations[agent]:
                learners[agent].finish(reward)
                outcomes.append(score(infos[agent]))
            else:
                actions[agent] = learners[agent].step(reward, obs[agent], infos[agent]["action_mask"])
        decisions += len(actions)
    return sum(outcomes) / len(outcomes), steps, decisions


def run_seed(
    config: RunConfig, seed: int, checkpointing: Checkpointing | None = None, live: LiveHub | None = None
) -> SeedResult:
    """All trials of one seed, with progress on stderr (and each trial row, and now and then a trial's frames,
    into `live`: launch.live).

    With `checkpointing`, a checkpoint every `checkpointing.every` trials, after the last trial, and when
    SIGINT/SIGTERM arrives (the trial under way is finished first, then KeyboardInterrupt is raised; a second
    signal stops at once); with `checkpointing.resume`, the seed continues from its checkpoint, if it has one.
    """
    label = f"{config.domain} seed {seed}"
    env = make(config.domain, **config.world_options)
    store = SeedCheckpoint(seed_dir(config.out, seed), seed) if checkpointing is not None else None
    every = checkpointing.every if checkpointing is not None else 0
    resume = checkpointing is not None and checkpointing.resume
    if store is not None and resume and (saved := store.load()) is not None:
        team = _resumed_team(config, env, saved, store.state_path)
        rows, steps_total, decisions_total, elapsed = saved.rows, saved.env_steps, saved.decisions, saved.wall_s
        _say(f"[{label}] resuming after trial {saved.trial} from {store.directory}")
    else:
        team, rows, steps_total, decisions_total, elapsed = build_team(config, env, seed), [], 0, 0, 0.0
        team.visited = {name: set() for name in team.fields}  # not kept in checkpoints: a resumed seed has none
    progress = Progress(label, config.trials, stream=sys.stderr)
    start = progress.start = time.perf_counter() - elapsed  # wall_s (and the ETA) continue from the checkpoint
    progress.recent = [r.success for r in rows[-WINDOW:]]
    with _stop_at_trial_boundary() as stop:
        for trial in range(len(rows) + 1, config.trials + 1):
            shown, recorded = live is not None and live.wants_board(), config.records(trial)
            frames: list[str] | None = [] if recorded or shown else None
            success, steps, decisions = play_trial(env, team, trial_seed(seed, trial), frames)
            outcome = outcome_label(success) if frames is not None else ""
            if frames is not None and recorded:
                path = Path(config.out) / "replays" / f"seed{seed}_trial{trial}.json"
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(recording(config.domain, seed, trial, frames, outcome)))
            steps_total += steps
            decisions_total += decisions
            counts = team.node_counts()
            rows.append(
                TrialsCsvRow(
                    seed, trial, success, steps, sum(counts.values()), team.epsilon(), time.perf_counter() - start
                )
            )
            progress.update(rows[-1])
            if live is not None:
                live.trial(seed, trial, success, rows[-1].nodes)
                if shown and frames is not None:
                    live.board(seed, trial, frames, outcome)
            if store is not None and (trial % every == 0 or trial == config.trials or stop.requested):
                store.save(
                    SeedState(
                        seed,
                        trial,
                        steps_total,
                        decisions_total,
                        time.perf_counter() - start,
                        {a: learner.state() for a, learner in team.learners.items()},
                        team.fields,
                        rows,
                    )
                )
            if stop.requested:
                where = (
                    f"; checkpoint in {store.directory}, continue with the same command and --resume {config.out}"
                    if store is not None
                    else ""
                )
                _say(f"[{label}] stopped after trial {trial}{where}")
                raise KeyboardInterrupt
    progress.close()
    pairs = None if team.visited is None else sum(len(v) for v in team.visited.values())
    return SeedResult(
        seed, rows, team.node_counts(), steps_total, decisions_total, time.perf_counter() - start, pairs_visited=pairs
    )


def _say(line: str) -> None:
    """One line on stderr in one write, so that lines of parallel seeds never interleave."""
    sys.stderr.write(line + "\n")
    sys.stderr.flush()


def _resumed_team(config: RunConfig, env, saved: SeedState, path: Path) -> Team:
    """The team of a seed's run rebuilt from its checkpoint: its fields, each learner's epsilon and RNG."""
    try:
        team = build_team(config, env, saved.seed, saved.fields)
        if set(team.fields) != set(saved.fields) or set(team.learners) != set(saved.learners):
            raise ValueError(
                f"it holds fields {sorted(saved.fields)} and agents {sorted(saved.learners)}, this "
                f"run has {sorted(team.fields)} and {sorted(team.learners)}"
            )
        for name, field in team.fields.items():
            if field.params != config.params:
                raise ValueError(f"field {name!r} has other parameters than this run")
        for agent, learner in team.learners.items():
            learner.load_state(saved.learners[agent])
    except ValueError as exc:
        raise CheckpointError(f"checkpoint {path} does not fit this run: {exc}") from None
    return team


class _StopRequest:
    """Set by SIGINT/SIGTERM while a seed runs; the run acts on it at the next trial boundary."""

    requested = False


@contextmanager
def _stop_at_trial_boundary() -> Iterator[_StopRequest]:
    """Turn the first SIGINT/SIGTERM into a stop request (a second one raises KeyboardInterrupt at once).

    Outside the main thread signals cannot be caught; the request then never comes."""
    stop = _StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def request(signum: int, frame: object) -> None:
        if stop.requested:
            raise KeyboardInterrupt
        stop.requested = True

    previous = {s: signal.signal(s, request) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def run_inprocess(
    config: RunConfig, checkpointing: Checkpointing | None = None, live: LiveHub | None = None
) -> list[SeedResult]:
    """Every seed of the run, in `config.workers` spawned processes (never forked); with `live`, one after
    another in this process, feeding the live view.

    With `checkpointing` the run writes config.out/run.json and its seeds' checkpoints (launch/checkpoint.py),
    or, with `checkpointing.resume`, continues the run in config.out from them.
    """
    if checkpointing is None and live is None:
        return run_tasks([(config, s) for s in config.seed_list], config.workers)
    if checkpointing is not None and checkpointing.resume:
        check_resume(config)
    elif checkpointing is not None:
        start_run(config)
    if live is not None:
        return [run_seed(config, s, checkpointing, live) for s in config.seed_list]
    return run_tasks([(config, s, checkpointing) for s in config.seed_list], config.workers)


def run_tasks(tasks: list[tuple], workers: int) -> list[SeedResult]:
    """Run tasks, each the arguments of one run_seed call (config, seed[, checkpointing]), in order of the
    list, on up to `workers` spawned processes. On KeyboardInterrupt, seeds not yet started are dropped and
    those under way stop at their next trial boundary (Ctrl-C reaches the workers too)."""
    if workers == 1 or len(tasks) == 1:
        return [run_seed(*task) for task in tasks]
    with ProcessPoolExecutor(
        max_workers=min(workers, len(tasks)), mp_context=get_context("spawn"), initializer=_ignore_sigint
    ) as pool:
        futures = [pool.submit(run_seed, *task) for task in tasks]
        try:
            return [f.result() for f in futures]
        except KeyboardInterrupt:
            for f in futures:
                f.cancel()
            raise


def _ignore_sigint() -> None:
    """Idle pool workers ignore Ctrl-C (the parent handles it); run_seed catches it while a seed runs."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
