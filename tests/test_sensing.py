"""NAM, CAT and joint-action sensing and the hybrid reward on hand-built positions (docs/model.md, section 3)."""

import numpy as np
import pytest

from world_server.domains import make
from world_server.sensing import (
    NAM_DIM,
    cat_state,
    hybrid_reward,
    joint_action_index,
    joint_action_members,
    joint_state,
    joint_states,
    nam_state,
    nearest_cells,
    team_states,
)

N, NE, E, SE, S, SW, W, NW, SAME = range(9)


def one_hot(i, n):
    v = np.zeros(n)
    v[i] = 1.0
    return v


def parts(state):
    return state[0], state[1], state[2:10], state[10], state[11], state[12:21]


def test_layout_and_length():
    s = nam_state(0, np.array([[3, 3], [9, 9]]), (6, 1))
    assert s.shape == (NAM_DIM,) and NAM_DIM == 21
    dt, dt_c, bt, do, do_c, bo = parts(s)
    assert dt + dt_c == pytest.approx(1) and do + do_c == pytest.approx(1)
    assert bt.sum() == 1 and np.all((s >= 0) & (s <= 1))


def test_nam_no_neighbour():
    """Alone: D_o = epsilon, B_o all zeros; target 3 away (>= sigma 2) gives D_t = epsilon, bearing NE."""
    dt, _, bt, do, _, bo = parts(nam_state(0, np.array([[3, 3], [9, 9], [3, 10]]), (6, 1)))
    assert dt == 0.001 and np.array_equal(bt, one_hot(NE, 8))
    assert do == 0.001 and not bo.any()


def test_nam_sigma_cut_off_on_target_distance():
    """Target 1 away (< sigma 2): D_t = 1/(1+1); with sigma 3, a target 2 away gives 1/3."""
    assert nam_state(0, np.array([[5, 5]]), (5, 6))[0] == pytest.approx(0.5)
    assert nam_state(0, np.array([[5, 5]]), (7, 3), sigma=3)[0] == pytest.approx(1 / 3)
    assert nam_state(0, np.array([[5, 5]]), (7, 3), sigma=2)[0] == 0.001


def test_nam_one_neighbour():
    """One neighbour at (+1, -1): A_I = (1, -1), d = 1 -> D_o = 0.5; bearing from A_I to me is SW."""
    _, _, _, do, do_c, bo = parts(nam_state(0, np.array([[5, 5], [6, 4], [12, 12]]), (0, 0)))
    assert do == pytest.approx(0.5) and do_c == pytest.approx(0.5)
    assert np.array_equal(bo, one_hot(SW, 9))


def test_nam_two_neighbours_centre_and_coincidence():
    """Neighbours at (-1, 0) and (+1, 0): centre (0, 0) coincides with me -> D_o = 1, bearing index 8.
    Neighbours at (-1, -1) and (0, -1): centre (-0.5, -1): |dx| = 0.5 is not < 0.5, so the bearing from the
    centre to me is SE, and d = 1 -> D_o = 0.5."""
    _, _, _, do, _, bo = parts(nam_state(1, np.array([[4, 5], [5, 5], [6, 5]]), (0, 0)))
    assert do == 1.0 and np.array_equal(bo, one_hot(SAME, 9))
    _, _, _, do, _, bo = parts(nam_state(2, np.array([[4, 4], [5, 4], [5, 5]]), (0, 0)))
    assert do == pytest.approx(0.5) and np.array_equal(bo, one_hot(SE, 9))


def test_nam_dead_zone_of_the_centre():
    """Neighbours at (+1, +1) and (-1, +1): centre (0, 1), so the bearing from the centre to me is N.
    Neighbours at (+1, 0) and (0, +1): centre (0.5, 0.5) is outside the dead zone (|d| < 0.5), so NW."""
    _, _, _, do, _, bo = parts(nam_state(0, np.array([[5, 5], [6, 6], [4, 6]]), (0, 0)))
    assert do == pytest.approx(0.5) and np.array_equal(bo, one_hot(N, 9))
    _, _, _, _, _, bo = parts(nam_state(0, np.array([[5, 5], [6, 5], [5, 6]]), (0, 0)))
    assert np.array_equal(bo, one_hot(NW, 9))


def test_nam_ignores_agents_at_or_beyond_sigma():
    """A neighbour 2 away with sigma 2 is not detectable; with sigma 3 it is."""
    team = np.array([[5, 5], [7, 5]])
    assert nam_state(0, team, (0, 0), sigma=2)[10] == 0.001
    assert nam_state(0, team, (0, 0), sigma=3)[10] == pytest.approx(1 / 3)


def test_cat_uses_whole_team_and_no_cut_off():
    """Team (5,5), (6,5), (5,7): centre relative to agent 0 is (1/3, 2/3), d = 2/3 -> D_o = 0.6; the bearing
    from the centre to me is (-1/3, -2/3): x inside the dead zone, so N. Target 2 away: D_t = 1/3 (no cut-off)."""
    dt, _, bt, do, _, bo = parts(cat_state(0, np.array([[5, 5], [6, 5], [5, 7]]), (7, 5)))
    assert dt == pytest.approx(1 / 3) and np.array_equal(bt, one_hot(E, 8))
    assert do == pytest.approx(0.6) and np.array_equal(bo, one_hot(N, 9))


def test_joint_state_and_action_encoding():
    team = np.array([[5, 5], [6, 5], [5, 7]])
    s = joint_state(team, (7, 5))
    assert s.shape == (30,)
    assert s[0] == pytest.approx(1 / 3) and s[10] == pytest.approx(0.5) and s[20] == pytest.approx(1 / 3)
    assert np.array_equal(s[2:10], one_hot(E, 8)) and np.array_equal(s[22:30], one_hot(NE, 8))
    for index in range(125):
        assert joint_action_index(joint_action_members(index, 3, 5), 5) == index
    assert joint_action_index((1, 4, 2), 5) == 1 * 25 + 4 * 5 + 2
    with pytest.raises(ValueError, match="out of range"):
        joint_action_members(125, 3, 5)


def test_hybrid_reward():
    """Agent 0 at (5,5), sheep (7,5): d_i = 2; team centre (16/3, 17/3) -> d_c = max(5/3, 2/3) = 5/3."""
    team = np.array([[5, 5], [6, 5], [5, 7]])
    assert hybrid_reward(0, team, (7, 5)) == pytest.approx(1 / (3 * (1 + 5 / 3)))


def test_cells_as_tuples_or_arrays_give_the_same_states():
    """The worlds pass lists of (x, y) tuples, the tests arrays: both give the same float64 vectors."""
    team = [(5, 5), (6, 4), (4, 6)]
    for i in range(3):
        for a, b in (
            (nam_state(i, team, (7, 5)), nam_state(i, np.array(team), (7, 5))),
            (cat_state(i, team, (7, 5)), cat_state(i, np.array(team), (7, 5))),
        ):
            assert a.dtype == np.float64 and np.array_equal(a, b)
        assert hybrid_reward(i, team, (7, 5)) == hybrid_reward(i, np.array(team), (7, 5))
    assert np.array_equal(joint_state(team, (7, 5)), joint_state(np.array(team), (7, 5)))


def test_team_states_are_the_single_agent_states_row_by_row():
    """One call for the whole team gives, per agent, the state of nam_state / cat_state (with its target and
    its row of extra floats), as fresh arrays; an empty team gives no rows."""
    rng = np.random.default_rng(5)
    extra = rng.random((7, 4))
    for n in (1, 2, 3, 5):
        for _ in range(50):
            team = tuple((int(x), int(y)) for x, y in rng.integers(0, 8, (n, 2)))
            targets = tuple((int(x), int(y)) for x, y in rng.integers(0, 8, (n, 2)))
            rows = tuple(int(r) for r in rng.integers(0, 7, n))
            nam = team_states(team, targets, 3.0, 0.01, extra=extra, rows=rows)
            cat = team_states(team, targets, 3.0, 0.01, cat=True)
            for i in range(n):
                assert np.array_equal(nam[i], nam_state(i, team, targets[i], 3.0, 0.01, extra[rows[i]]))
                assert np.array_equal(cat[i], cat_state(i, team, targets[i], 0.01))
            assert nam.flags.writeable and nam.shape == (n, NAM_DIM + 4)
    assert team_states((), (), 2.0, 0.001).shape == (0, NAM_DIM)


def test_bad_cells_and_rows_are_named():
    """The kernels check the packed cells' length and the rows (nothing checks an index in compiled code)."""
    team, extra = ((1, 1), (2, 2)), np.zeros((3, 2))
    with pytest.raises(ValueError, match="rows"):
        team_states(team, ((0, 0), (0, 0)), 2.0, 0.01, extra=extra, rows=(0, 3))
    with pytest.raises(ValueError, match="1 targets"):
        team_states(team, ((0, 0),), 2.0, 0.01)
    with pytest.raises(ValueError, match="agent 2 is not one of a team of 2"):
        nam_state(2, team, (0, 0))
    with pytest.raises(ValueError, match="members"):
        joint_states(team, ((0, 0),))
    with pytest.raises(ValueError, match="no cells"):
        nearest_cells(team, ())


@pytest.mark.parametrize("domain", ["minefield", "herding", "traffic"])
def test_world_states_carry_numpys_own_float64_dtype(domain) -> None:
    """The field's fast paths test a state's dtype by identity first; an array returned by a numba kernel would
    carry a copy of the dtype (the sensing kernels write into arrays the Python side allocates instead)."""
    env = make(domain, **({"team": "joint"} if domain == "herding" else {}))
    obs, _ = env.reset(seed=0)
    obs2 = env.step({a: 0 for a in env.agents})[0]
    for state in [*obs.values(), *obs2.values()]:
        assert state.dtype is np.dtype(np.float64)
    if domain == "herding":  # NAM as well as joint
        env = make(domain)
        obs, _ = env.reset(seed=0)
        assert all(state.dtype is np.dtype(np.float64) for state in obs.values())
