"""MinefieldWorld rules and sensing on hand-built positions."""

from typing import Any

import numpy as np
import pytest

from world_server.domains.minefield import AGENT, MinefieldWorld


def world_at(pos, heading, target, mines=(), max_steps=30) -> MinefieldWorld:
    """A world reset and then arranged by hand."""
    w = MinefieldWorld(max_steps=max_steps)
    w.reset(seed=0)
    w.set_mines(list(mines))
    w.pos, w.heading, w.target, w.steps = pos, heading, target, 0
    return w


def test_sonar_and_bearing_layout():
    """Heading N at (5,5): left (W) border 6 away -> 1/6, front-left mine at (3,3) 2 away -> 1/2,
    front (N) border 6 away, front-right (NE) border 6 away, right (E) mine at (7,5) 2 away.
    Target due south: relative bearing 4 (behind)."""
    w = world_at((5, 5), 0, (5, 12), mines=[(3, 3), (7, 5)])
    obs = w.observe()
    sonar = obs[0:10:2]
    assert sonar == pytest.approx([1 / 6, 1 / 2, 1 / 6, 1 / 6, 1 / 2])
    assert obs[1:10:2] == pytest.approx(1 - sonar)
    assert obs[10:].tolist() == [0, 0, 0, 0, 1, 0, 0, 0]
    assert w.observation_space(AGENT).contains(obs)


def test_bearing_is_relative_to_heading():
    """Target NE of the vehicle: heading N sees it at 1 (front-right); heading E sees it at 7 (front-left)."""
    assert np.argmax(world_at((5, 5), 0, (9, 1)).observe()[10:]) == 1
    assert np.argmax(world_at((5, 5), 2, (9, 1)).observe()[10:]) == 7


def test_turns_then_moves():
    """Action 4 (+90) from heading N moves east; action 0 (-90) moves west; action 1 (-45) moves NW."""
    for action, expected in ((4, (6, 5)), (0, (4, 5)), (1, (4, 4)), (2, (5, 4))):
        w = world_at((5, 5), 0, (12, 12))
        w.step({AGENT: action})
        assert w.pos == expected


def test_reaching_target_succeeds_with_reward_one():
    w = world_at((5, 5), 2, (6, 5))
    _, rew, term, trunc, info = w.step({AGENT: 2})
    assert rew[AGENT] == 1.0 and term[AGENT] and not trunc[AGENT]
    assert info[AGENT]["success"] and info[AGENT]["outcome"] == "success"
    assert w.agents == []


@pytest.mark.parametrize(
    "pos,heading,mines,outcome",
    [
        ((5, 5), 2, [(6, 5)], "crash"),  # into a mine
        ((15, 5), 2, [], "crash"),  # off the east border
    ],
)
def test_mines_and_borders_end_the_trial(pos, heading, mines, outcome):
    w = world_at(pos, heading, (0, 0), mines=mines)
    _, rew, term, _, info = w.step({AGENT: 2})
    assert rew[AGENT] == 0.0 and term[AGENT]
    assert not info[AGENT]["success"] and info[AGENT]["outcome"] == outcome


def test_timeout_is_a_truncated_failure():
    w = world_at((5, 5), 0, (12, 12), max_steps=2)
    w.step({AGENT: 4})  # east
    _, rew, term, trunc, info = w.step({AGENT: 0})  # back north
    assert trunc[AGENT] and not term[AGENT] and rew[AGENT] == 0.0
    assert info[AGENT]["outcome"] == "timeout"


def test_same_seed_same_layout_different_seed_differs():
    a, b, c = MinefieldWorld(), MinefieldWorld(), MinefieldWorld()
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    c.reset(seed=8)
    assert (a.pos, a.target, a.heading) == (b.pos, b.target, b.heading)
    assert a.mines == b.mines and np.array_equal(oa[AGENT], ob[AGENT])
    assert a.mines != c.mines
    assert len(a.mines) == 10 and a.pos not in a.mines and a.target not in a.mines


def numpy_layout(rng: np.random.Generator, size: int = 16, n_mines: int = 10) -> tuple:
    """The layout numpy's Generator draws: the cells of vehicle, target and mines, then the heading."""
    cells = rng.choice(size * size, n_mines + 2, replace=False).tolist()
    xy = [(c % size, c // size) for c in cells]
    return xy[0], xy[1], frozenset(xy[2:]), int(rng.integers(8))


@pytest.mark.parametrize("size, n_mines", [(16, 10), (4, 13), (120, 400)])
def test_layouts_are_those_of_numpys_generator(size, n_mines):
    """reset(seed) places what np.random.default_rng(seed).choice and .integers draw, seed for seed (ints in
    and beyond the compiled seeding's range, and a SeedSequence), and reset() continues that stream."""
    seeds: list[Any] = [0, 1, 7, 2**32 - 1, 2**32, 2**70, np.random.SeedSequence(5)]
    seeds += np.random.default_rng(3).integers(0, 2**32, 40).tolist()
    w = MinefieldWorld(size=size, n_mines=n_mines)
    for seed in seeds:
        rng = np.random.default_rng(seed)
        for s in (seed, None, None):
            w.reset(seed=s)
            assert (w.pos, w.target, w.mines, w.heading) == numpy_layout(rng, size, n_mines)


def test_observations_are_fresh_arrays():
    """Two equal observations are separate, writable arrays: a learner may keep or change one."""
    w = world_at((5, 5), 0, (5, 12))
    a, b = w.observe(), w.observe()
    assert np.array_equal(a, b) and a is not b and a.flags.writeable
    a[0] = 0.5
    assert w.observe()[0] == b[0] != 0.5


def test_mines_off_the_field_are_rejected():
    with pytest.raises(ValueError, match="off the 16 x 16 field"):
        world_at((5, 5), 0, (5, 12), mines=[(16, 3)])


def test_bad_configuration_is_rejected():
    with pytest.raises(ValueError, match="n_mines"):
        MinefieldWorld(n_mines=300)
    with pytest.raises(ValueError, match="max_steps"):
        MinefieldWorld(max_steps=0)
