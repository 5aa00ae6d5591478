"""The worlds pass PettingZoo's own conformance checks (Parallel API, AEC via parallel_to_aec, seeding,
max cycles)."""

import types

import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test, seed_test
from pettingzoo.utils.conversions import parallel_to_aec

from world_server.domains import DOMAINS

WORLDS = {
    "minefield": lambda **kw: DOMAINS["minefield"](**kw),
    "herding-nam": lambda **kw: DOMAINS["herding"](team="nam", **kw),
    "herding-cat": lambda **kw: DOMAINS["herding"](team="cat", **kw),
    "herding-joint": lambda **kw: DOMAINS["herding"](team="joint", **kw),
    "herding-encircle": lambda **kw: DOMAINS["herding"](team="nam", sheep_model="encircle", **kw),
    "herding-ego": lambda **kw: DOMAINS["herding"](team="nam", sheep_model="encircle", frame="ego", **kw),
    "herding-ego-team-weight": lambda **kw: DOMAINS["herding"](
        team="nam", sheep_model="encircle", frame="ego", team_weight=0.25, **kw
    ),
    "herding-joint-ego": lambda **kw: DOMAINS["herding"](team="joint", frame="ego", **kw),
    # bigger worlds: shepherds 3/8/32, sheep 1/4, size 16/48/64
    "herding-nam-8x4-48": lambda **kw: DOMAINS["herding"](team="nam", shepherds=8, sheep=4, size=48, **kw),
    "herding-cat-32x1-64": lambda **kw: DOMAINS["herding"](team="cat", shepherds=32, size=64, **kw),
    "herding-nam-32x4-16": lambda **kw: DOMAINS["herding"](
        team="nam", shepherds=32, sheep=4, sheep_model="encircle", **kw
    ),
    "herding-joint-4x4-16": lambda **kw: DOMAINS["herding"](team="joint", shepherds=4, sheep=4, **kw),
}
if "traffic" in DOMAINS:
    WORLDS["traffic-3"] = lambda **kw: DOMAINS["traffic"](vehicles=3, **kw)
    WORLDS["traffic-4"] = lambda **kw: DOMAINS["traffic"](vehicles=4, **kw)
    # generated grid maps: 6, 16 and 32 vehicles
    WORLDS["traffic-grid3x3-6"] = lambda **kw: DOMAINS["traffic"](map="grid:3x3", vehicles=6, **kw)
    WORLDS["traffic-grid5x5-16"] = lambda **kw: DOMAINS["traffic"](map="grid:5x5", vehicles=16, **kw)
    WORLDS["traffic-grid9x9-32"] = lambda **kw: DOMAINS["traffic"](map="grid:9x9", vehicles=32, **kw)


@pytest.fixture(params=sorted(WORLDS))
def make_world(request):
    return WORLDS[request.param]


def test_parallel_api(make_world):
    world = make_world()
    # the checks run per agent and step: a team of 16-32 covers in 50 cycles what 3-8 agents do in 200
    parallel_api_test(world, num_cycles=200 if len(world.possible_agents) <= 8 else 50)


def test_parallel_seed(make_world):
    parallel_seed_test(make_world, num_cycles=100)


def test_aec_api(make_world):
    api_test(parallel_to_aec(make_world()), num_cycles=100)


def test_aec_seed(make_world):
    seed_test(lambda: parallel_to_aec(make_world()), num_cycles=100)


@pytest.mark.parametrize("name", [w for w in sorted(WORLDS) if w != "minefield"])
def test_max_cycles(name):
    """max_cycles_test needs trials that cannot end before the step limit under random actions; a random
    minefield vehicle crashes within a few steps, so minefield's limit is tested in test_minefield.py."""

    def make_world(max_cycles: int):
        # max_cycles_test draws actions with action_space(agent).sample(): seed the spaces, or an unlucky draw
        # (two traffic vehicles colliding) ends a trial before the limit and the test flakes
        world = WORLDS[name](max_steps=max_cycles)
        for i, agent in enumerate(world.possible_agents):
            world.action_space(agent).seed(i)
        return world

    module = types.SimpleNamespace(
        parallel_env=make_world, env=lambda max_cycles: parallel_to_aec(make_world(max_cycles))
    )
    max_cycles_test(module)
