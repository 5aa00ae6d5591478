"""The in-process runner: one domain, its learners and their local fields in one process, no bus.

It uses the same pure pieces as the distributed system (domains, CognitiveField, TDFalconLearner, the policy
mapping and the trial seeds), so the two modes cannot drift apart.
"""

from __future__ import annotations

import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from agent_node.learner import TDFalconLearner, agent_rng
from launch.config import RunConfig
from launch.replay import recording
from launch.results import Progress, SeedResult, TrialRow
from policy_store.field import CognitiveField
from policy_store.mapping import policy_mapping
from world_server.domains import make, trial_seed


@dataclass
class Team:
    """The learners of one seed's run and the fields they map onto."""

    learners: dict[str, TDFalconLearner]
    fields: dict[str, CognitiveField]

    def node_counts(self) -> dict[str, int]:
        return {name: f.n_nodes for name, f in self.fields.items()}

    def epsilon(self) -> float:
        return float(np.mean([learner.epsilon for learner in self.learners.values()]))


def build_team(config: RunConfig, env, seed: int) -> Team:
    """One learner per agent of the world, each on the field its policy mapping names."""
    params = config.params
    mapping = policy_mapping(env.possible_agents, config.sharing)
    fields: dict[str, CognitiveField] = {}
    learners: dict[str, TDFalconLearner] = {}
    for index, agent in enumerate(env.possible_agents):
        state_dim = env.observation_space(agent).shape[0]
        n_actions = int(env.action_space(agent).n)
        name = mapping[agent]
        if name not in fields:
            fields[name] = CognitiveField(state_dim, n_actions, params)
        learners[agent] = TDFalconLearner(fields[name], n_actions, params, agent_rng(seed, index))
    return Team(learners, fields)


def play_trial(env, team: Team, world_seed: int, frames: list[str] | None = None) -> tuple[float, int, int]:
    """Play one trial to its end. Returns (success fraction over agents, env steps, agent decisions).

    With `frames` given, the world's text picture before the first step and after every step is appended.
    """
    learners = team.learners
    obs, infos = env.reset(seed=world_seed)
    if frames is not None:
        frames.append(env.text())
    actions = {a: learners[a].start(obs[a], infos[a]["action_mask"]) for a in env.agents}
    decisions, steps, outcomes = len(actions), 0, []
    while actions:
        obs, rewards, terminations, truncations, infos = env.step(actions)
        steps += 1
        if frames is not None:
            frames.append(env.text())
        actions = {}
        for agent, reward in rewards.items():
            if terminations[agent] or truncations[agent]:
                learners[agent].finish(reward)
                outcomes.append(bool(infos[agent].get("success", False)))
            else:
                actions[agent] = learners[agent].step(reward, obs[agent], infos[agent]["action_mask"])
        decisions += len(actions)
    return float(np.mean(outcomes)), steps, decisions


def run_seed(config: RunConfig, seed: int) -> SeedResult:
    """All trials of one seed, with progress on stderr."""
    env = make(config.domain, **config.world_options)
    team = build_team(config, env, seed)
    progress = Progress(f"{config.domain} seed {seed}", config.trials, stream=sys.stderr)
    rows: list[TrialRow] = []
    steps_total = decisions_total = 0
    start = time.perf_counter()
    for trial in range(1, config.trials + 1):
        frames = [] if config.records(trial) else None
        success, steps, decisions = play_trial(env, team, trial_seed(seed, trial), frames)
        if frames is not None:
            outcome = {1.0: "success", 0.0: "failure"}.get(success, f"success {success:.2f}")
            path = Path(config.out) / "replays" / f"seed{seed}_trial{trial}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(recording(config.domain, seed, trial, frames, outcome)))
        steps_total += steps
        decisions_total += decisions
        counts = team.node_counts()
        rows.append(TrialRow(seed, trial, success, steps, sum(counts.values()), team.epsilon(),
                             time.perf_counter() - start))
        progress.update(rows[-1])
    progress.close()
    return SeedResult(seed, rows, team.node_counts(), steps_total, decisions_total,
                      time.perf_counter() - start)


def run_inprocess(config: RunConfig) -> list[SeedResult]:
    """Every seed of the run, in `config.workers` spawned processes (never forked)."""
    return run_tasks([(config, s) for s in config.seed_list], config.workers)


def run_tasks(tasks: list[tuple[RunConfig, int]], workers: int) -> list[SeedResult]:
    """Run (config, seed) tasks, in order of the list, on up to `workers` spawned processes."""
    if workers == 1 or len(tasks) == 1:
        return [run_seed(c, s) for c, s in tasks]
    with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=get_context("spawn")) as pool:
        return list(pool.map(run_seed, *zip(*tasks)))
