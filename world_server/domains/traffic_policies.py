"""Baseline policies of the traffic world: they measure the world, they do not learn.

Each policy sees the full TrafficWorld state and returns one action per vehicle on the road. `make_policy(name,
rng)` builds one for a trial; `play(world, name, seed)` plays a trial and returns each vehicle's outcome.

- "random": a uniformly random valid action per vehicle.
- "shortest": greedy along the road distance to the current target (the move whose end square is nearest the
  target, speed 2 when it helps; random among equal ones), blind to other vehicles.
- "avoiding": the same greedy driving with prioritised, collision-free planning. Each trial draws a random
  priority order. Vehicles plan one after another in that order; a vehicle considers only moves that do not
  collide (by the world's own rule, `traffic.collisions`) with the moves already chosen, nor with the
  vehicles still to plan standing still, so staying is always safe and the team never collides. It drives by
  road distances computed around the squares of the higher-priority vehicles (where they are and where they are
  going), so it gives way by detouring round a block; when no such way exists it uses plain distances and
  waits.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from world_server.domains.traffic import AGENT_IDS, Cell, Route, TrafficWorld, collisions, road_distances

Policy = Callable[[TrafficWorld], dict[str, int]]
POLICIES = ("random", "shortest", "avoiding")


def make_policy(name: str, rng: np.random.Generator, vehicles: int = 6) -> Policy:
    """A fresh policy of the named kind for one trial of up to `vehicles` vehicles, drawing its randomness from
    `rng` (the priority order of "avoiding" is a permutation of at least six, so a team of up to six draws the
    same one whatever its size)."""
    if name == "random":
        return lambda world: {a: int(rng.choice(np.flatnonzero(world.map.masks[world.pos[a]]))) for a in world.agents}
    if name == "shortest":
        return lambda world: {
            a: _greedy(world, a, world.map.dist[world.current_target(a)], {}, rng)[0] for a in world.agents
        }
    if name == "avoiding":
        ranked = max(6, vehicles)
        rank = dict(zip(AGENT_IDS[:ranked], rng.permutation(ranked)))
        return lambda world: _avoiding(world, sorted(world.agents, key=rank.__getitem__), rng)
    raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(POLICIES)}")


def _greedy(
    world: TrafficWorld, agent: str, dist: dict[Cell, int], fixed: dict[str, Route], rng: np.random.Generator
) -> tuple[int, Route]:
    """The move of `agent` whose end square is nearest by `dist` among those that do not collide with the
    routes in `fixed` (unknown squares count as unreachable); random among equal ones."""
    best: list[tuple[int, Route]] = []
    best_d = None
    for action, route in enumerate(world.map.routes[world.pos[agent]]):
        if route is None or (fixed and collisions({**fixed, agent: route}, world.map.city_at)):
            continue
        d = dist.get(route[-1], 1 << 30)
        if best_d is None or d < best_d:
            best, best_d = [(action, route)], d
        elif d == best_d:
            best.append((action, route))
    return best[0] if len(best) == 1 else best[int(rng.integers(len(best)))]


def _avoiding(world: TrafficWorld, order: list[str], rng: np.random.Generator) -> dict[str, int]:
    """One step of prioritised planning over the vehicles in `order` (highest priority first)."""
    fixed: dict[str, Route] = {a: (world.pos[a],) for a in order}
    cities = world.map.city_at
    actions = {}
    for k, agent in enumerate(order):
        del fixed[agent]
        target = world.current_target(agent)
        dist = world.map.dist[target]
        blocked = {c for a in order[:k] for c in fixed[a] if c not in cities}
        if blocked:
            around = road_distances(world.map.cities[target], world.map.routes.keys() - blocked)
            dist = around if world.pos[agent] in around else dist
        actions[agent], fixed[agent] = _greedy(world, agent, dist, fixed, rng)
    return actions


def play(world: TrafficWorld, name: str, seed: int) -> dict[str, str]:
    """Play one trial of policy `name` (randomness from `seed`); returns each vehicle's outcome."""
    policy = make_policy(name, np.random.default_rng(seed), len(world.possible_agents))
    world.reset(seed=seed)
    outcomes = {}
    while world.agents:
        _, _, terms, truncs, infos = world.step(policy(world))
        outcomes.update({a: infos[a]["outcome"] for a in infos if terms[a] or truncs[a]})
    return outcomes
