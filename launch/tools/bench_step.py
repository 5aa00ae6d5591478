"""Step benchmark (`falconet bench step`): in-process env steps per second and where a step's time goes.

For each configuration (minefield, herding with NAM, CAT and joint sensing, traffic with 4 vehicles) one seed
plays a fixed number of trials twice with the in-process runner's own pieces (RunConfig, build_team and
play_trial), after one warm-up trial from a throwaway team whose CPU time is reported on its own ("first ms":
in a fresh process it loads the compiled kernels, from numba's cache in JIT mode, which the passes would
otherwise count as step time). The first pass is untimed inside: it gives steps/s (wall clock) and the CPU time per
step. The second pass, the same trials again from a fresh team, times every part of a step:
- sensing: the world's observation method (the NAM / CAT / joint state, the minefield sonar),
- world: env.reset and env.step without their sensing (moves, rules, rewards, masks),
- field: the fields' predict and learn calls,
- learner: start / step / finish of the learners without their field calls,
- loop: the rest of the runner's loop (dicts of actions, outcome bookkeeping).
The shares are thread CPU time (so that other processes on a busy machine count less), in microseconds per env
step, less the timers' own cost (measured on a no-op before each pass); the learner is also given per decision.
The worlds and learners are seeded, so both passes play the same trials; the benchmark checks that they take the
same number of steps.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from launch.config import RunConfig
from launch.inprocess import Team, build_team, play_trial
from world_server.domains import make, trial_seed

CONFIGS: dict[str, tuple[str, dict[str, Any]]] = {
    "minefield": ("minefield", {}),
    "herding-nam": ("herding", {"sensing": "nam"}),
    "herding-cat": ("herding", {"sensing": "cat"}),
    "herding-joint": ("herding", {"sensing": "joint"}),
    "traffic-4": ("traffic", {"domain_options": {"vehicles": 4}}),
}
SENSING_METHOD = {"minefield": "observe", "herding": "_observations", "traffic": "observations"}
"""The world method that computes observations, per domain, in reset and in step: its time is the sensing share."""
PARTS = ("world", "sensing", "learner", "field", "loop")
PARENT = {"world": "loop", "sensing": "world", "learner": "loop", "field": "learner"}
"""The share whose timed call encloses each timed part's calls."""
DEFAULT_TRIALS = 100
SEED = 0
CALIBRATION_CALLS = 20_000
clock = time.thread_time


class Clock:
    """Accumulated CPU seconds and call counts per part, with the wrappers that time a callable into a part."""

    def __init__(self) -> None:
        self.seconds = dict.fromkeys(PARTS, 0.0)
        self.calls = dict.fromkeys(PARTS, 0)

    def timed(self, part: str, fn: Callable[..., Any], inner: tuple[str, ...] = ()) -> Callable[..., Any]:
        """`fn` timed into `part`, minus the time the parts in `inner` gained during the call."""
        seconds, calls = self.seconds, self.calls

        def call(*args: Any, **kwargs: Any) -> Any:
            before = sum(seconds[p] for p in inner)
            start = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                seconds[part] += clock() - start - (sum(seconds[p] for p in inner) - before)
                calls[part] += 1

        return call


def timer_cost() -> tuple[float, float]:
    """CPU seconds a timed call adds inside its own share and outside it (to its parent), from a no-op."""
    probe = Clock()
    noop = probe.timed("world", lambda: None, inner=("sensing",))
    start = clock()
    for _ in range(CALIBRATION_CALLS):
        noop()
    total = (clock() - start) / CALIBRATION_CALLS
    start = clock()
    for _ in range(CALIBRATION_CALLS):
        pass
    total -= (clock() - start) / CALIBRATION_CALLS
    inside = probe.seconds["world"] / CALIBRATION_CALLS
    return inside, max(total - inside, 0.0)


class _TimedField:
    """A field whose predict and learn are timed into the clock's field share."""

    def __init__(self, field: Any, clock: Clock) -> None:
        self.predict = clock.timed("field", field.predict)
        self.learn = clock.timed("field", field.learn)


def _instrument(env: Any, domain: str, team: Team, clock: Clock) -> None:
    """Wrap the world's sensing, reset and step, each learner's calls and its field in the clock's timers."""
    method = SENSING_METHOD[domain]
    setattr(env, method, clock.timed("sensing", getattr(env, method)))
    env.reset = clock.timed("world", env.reset, inner=("sensing",))
    env.step = clock.timed("world", env.step, inner=("sensing",))
    for learner in team.learners.values():
        learner.field = _TimedField(learner.field, clock)
        for name in ("start", "step", "finish"):
            setattr(learner, name, clock.timed("learner", getattr(learner, name), inner=("field",)))


def _warm_up(config: RunConfig) -> float:
    """CPU seconds of trial 1 of seed SEED played by a throwaway world and team (the process's first calls of
    this configuration's kernels)."""
    env = make(config.domain, **config.world_options)
    start = clock()
    play_trial(env, build_team(config, env, SEED), trial_seed(SEED, 1))
    return clock() - start


def _play(config: RunConfig, trials: int, timers: Clock | None) -> tuple[float, float, int, int]:
    """Play `trials` trials of seed SEED from a fresh team: (wall seconds, CPU seconds, env steps, decisions)."""
    env = make(config.domain, **config.world_options)
    team = build_team(config, env, SEED)
    if timers is not None:
        _instrument(env, config.domain, team, timers)
    steps = decisions = 0
    wall, cpu = time.perf_counter(), clock()
    for trial in range(1, trials + 1):
        _, s, d = play_trial(env, team, trial_seed(SEED, trial))
        steps, decisions = steps + s, decisions + d
    return time.perf_counter() - wall, clock() - cpu, steps, decisions


def bench_config(name: str, trials: int) -> dict[str, Any]:
    """One row: steps/s and CPU µs per step of the plain pass, then µs per step of each part (and the learner
    per decision) from the timed pass."""
    domain, kwargs = CONFIGS[name]
    config = RunConfig(domain, trials=trials, **kwargs)
    first = _warm_up(config)
    wall, cpu, steps, decisions = _play(config, trials, None)
    inside, outside = timer_cost()
    timers = Clock()
    _, timed_cpu, timed_steps, _ = _play(config, trials, timers)
    if timed_steps != steps:
        raise RuntimeError(f"{name}: the timed pass took {timed_steps} steps, the plain pass {steps}")
    seconds, calls = timers.seconds, timers.calls
    shares = {p: seconds[p] - calls[p] * inside for p in PARENT}
    for child, parent in PARENT.items():
        if parent in shares:
            shares[parent] -= calls[child] * outside
    overhead = sum(calls.values()) * (inside + outside)
    shares["loop"] = timed_cpu - overhead - sum(shares.values())
    row: dict[str, Any] = {
        "config": name,
        "trials": trials,
        "steps": steps,
        "decisions": decisions,
        "steps_per_s": steps / wall,
        "cpu_us_per_step": 1e6 * cpu / steps,
        "first_trial_ms": 1e3 * first,
    }
    row.update({f"{p}_us": 1e6 * max(shares[p], 0.0) / steps for p in PARTS})
    row["learner_us_per_decision"] = 1e6 * max(shares["learner"], 0.0) / decisions
    return row


def format_table(rows: list[dict[str, Any]]) -> str:
    header = f"{'config':<14} {'steps':>7} {'steps/s':>9} {'cpu us':>8}" + "".join(f" {p:>8}" for p in PARTS)
    lines = [header + f" {'learner/dec':>11} {'first ms':>8}"]
    for r in rows:
        shares = "".join(f" {r[p + '_us']:>8.1f}" for p in PARTS)
        lines.append(
            f"{r['config']:<14} {r['steps']:>7} {r['steps_per_s']:>9.0f} {r['cpu_us_per_step']:>8.1f}"
            f"{shares} {r['learner_us_per_decision']:>11.1f} {r['first_trial_ms']:>8.1f}"
        )
    lines.append(
        "steps/s: wall clock; the rest: CPU µs per env step (learner/dec: per decision), but first ms: CPU ms of "
        "the warm-up trial; "
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs"
    )
    return "\n".join(lines)


def bench_step(configs: list[str], trials: int) -> list[dict[str, Any]]:
    unknown = [c for c in configs if c not in CONFIGS]
    if unknown:
        raise ValueError(f"unknown configuration {', '.join(unknown)}; choose from {', '.join(CONFIGS)}")
    if trials < 1:
        raise ValueError(f"--trials must be >= 1, got {trials}")
    return [bench_config(c, trials) for c in configs]


def step_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="falconet bench step", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--trials", type=int, default=DEFAULT_TRIALS, help=f"trials per configuration (default {DEFAULT_TRIALS})"
    )
    parser.add_argument(
        "--config",
        action="append",
        choices=list(CONFIGS),
        default=None,
        help="a configuration to run (repeatable; default all)",
    )
    parser.add_argument("--json", default=None, metavar="FILE", help="also write the rows as JSON to FILE")
    args = parser.parse_args(argv)
    rows = bench_step(args.config or list(CONFIGS), args.trials)
    print(format_table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


__all__ = ["CONFIGS", "PARTS", "bench_step", "format_table", "step_main"]
