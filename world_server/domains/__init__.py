"""The domains: pure, seeded simulations with the PettingZoo Parallel API and no knowledge of the bus."""

from __future__ import annotations

from typing import Any

import numpy as np

from world_server import rng
from world_server.domains.echo import EchoWorld
from world_server.domains.herding import HerdingWorld
from world_server.domains.minefield import MinefieldWorld
from world_server.domains.traffic import TrafficWorld

DOMAINS: dict[str, type] = {
    "minefield": MinefieldWorld,
    "herding": HerdingWorld,
    "traffic": TrafficWorld,
    "echo": EchoWorld,
}


def make(name: str, **options: Any) -> Any:
    """A new world of the named domain; unknown names and options are a ValueError naming them."""
    try:
        cls = DOMAINS[name]
    except KeyError:
        raise ValueError(f"unknown domain {name!r}; choose one of {sorted(DOMAINS)}") from None
    try:
        return cls(**options)
    except TypeError as exc:
        raise ValueError(f"bad option for domain {name!r}: {exc}") from None


def score(info: dict[str, Any]) -> float:
    """An agent's share of its trial's success, from its final info: info["score"] when the world gives one
    (herding: the fraction of the sheep corralled), else 1.0 on success and 0.0 otherwise. A trial's success is
    the mean over its agents (docs/worlds.md)."""
    return float(info.get("score", bool(info.get("success", False))))


def trial_seed(seed: int, trial: int) -> int:
    """The world seed of trial `trial` (from 1) of seed `seed`'s run; both run modes use it."""
    if (
        isinstance(seed, int)
        and isinstance(trial, int)
        and 0 <= seed <= rng.MAX_FAST_SEED
        and 0 <= trial <= rng.MAX_FAST_SEED
    ):
        return int(rng.sequence_word(seed, trial))  # the same word, without numpy's per-call overhead
    return int(np.random.SeedSequence([seed, trial]).generate_state(1)[0])
