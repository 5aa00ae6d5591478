"""HerdingWorld rules on hand-built positions, determinism, and the baselines that make it a real game."""

import numpy as np
import pytest

from world_server.domains import herding_policies as policies
from world_server.domains.herding import MOVES, SHEPHERDS, WAYS, HerdingWorld, _ego_moves, to_ego
from world_server.grid import DIRECTIONS
from world_server.sensing import hybrid_rewards_each

STAY, N, E, S, W = range(5)


NEAREST = dict(sheep_model="nearest", alert_radius=4)  # the rules below are easiest to see with this sheep


def world_at(sheep, shepherds, steps=0, **kw) -> HerdingWorld:
    w = HerdingWorld(**kw)
    w.reset(seed=0)
    w.sheep, w.shepherds, w.steps = sheep, list(shepherds), steps
    return w


def act(w, *moves):
    return w.step(dict(zip(SHEPHERDS, moves)))


def test_start_positions():
    """Shepherds on the west, north and east borders (corners excluded); the sheep at the centre cell."""
    w = HerdingWorld()
    for seed in range(20):
        w.reset(seed=seed)
        (xw, yw), (xn, yn), (xe, ye) = w.shepherds
        assert xw == 0 and yn == 0 and xe == 15 and all(1 <= v <= 14 for v in (yw, xn, ye))
        assert w.sheep == (7, 7)


def test_shepherd_moves_and_masks():
    """Moves are one square; off the field, into the sheep or into another shepherd is masked and a no-op."""
    w = world_at((7, 7), [(0, 5), (7, 6), (8, 8)])
    masks = w.action_masks()
    assert masks[0].tolist() == [1, 1, 1, 1, 0]  # west border: W invalid
    assert masks[1].tolist() == [1, 1, 1, 0, 1]  # S is the sheep
    act(w, E, N, W)
    assert w.shepherds == [(1, 5), (7, 5), (7, 8)]
    w = world_at((7, 7), [(0, 5), (7, 6), (8, 8)])
    act(w, W, S, STAY)  # invalid moves do nothing
    assert w.shepherds == [(0, 5), (7, 6), (8, 8)]


def test_two_shepherds_into_one_cell():
    """The later shepherd (agent order) that moves into a cell just taken stays where it was."""
    w = world_at((12, 12), [(3, 4), (4, 3), (14, 14)])
    act(w, E, S, STAY)
    assert w.shepherds[:2] == [(4, 4), (4, 3)]


def test_sheep_grazes_unless_alerted_and_moves_every_second_step():
    """No shepherd within 4: the sheep stays. A shepherd north-west within 4 blocks N and W: on step 2 (not
    step 1) the sheep moves towards the nearest open border, here east (15 - 9 = 6 < 15 - 7 = 8)."""
    far = world_at((7, 7), [(0, 1), (7, 0), (15, 14)], **NEAREST)
    act(far, STAY, STAY, STAY)
    act(far, STAY, STAY, STAY)
    assert far.sheep == (7, 7)
    w = world_at((9, 7), [(6, 4), (1, 1), (1, 14)], **NEAREST)
    act(w, STAY, STAY, STAY)
    assert w.sheep == (9, 7)
    act(w, STAY, STAY, STAY)
    assert w.sheep == (10, 7)


def test_sheep_takes_the_one_open_way():
    """Shepherds north-west, north-east and north within reach block N, W and E: the sheep walks south."""
    w = world_at((7, 7), [(5, 5), (9, 5), (7, 4)], steps=1, **NEAREST)
    act(w, STAY, STAY, STAY)
    assert w.sheep == (7, 8)


def test_sheep_blocked_everywhere_stays():
    """Shepherds west, east and south-ish within reach, and one north: every way is blocked."""
    w = world_at((7, 7), [(5, 7), (9, 6), (8, 9)], steps=1, **NEAREST)  # W; NE blocks N, E; SE blocks S, E
    act(w, STAY, STAY, STAY)
    assert w.sheep == (7, 7)


def test_sheep_ties_are_broken_by_the_seeded_rng():
    """From (7,7) with a lone shepherd south-east within reach, N and W are both 7 away: both occur."""
    seen = set()
    for seed in range(20):
        w = HerdingWorld(**NEAREST)
        w.reset(seed=seed)
        w.sheep, w.shepherds, w.steps = (7, 7), [(10, 10), (1, 14), (14, 14)], 1
        act(w, STAY, STAY, STAY)
        seen.add(w.sheep)
    assert seen == {(7, 6), (6, 7)}


def test_corral_success_rewards_everyone():
    w = world_at((6, 14), [(5, 12), (7, 12), (6, 13)], steps=1, corral=(4, 11))
    obs, rew, term, trunc, info = act(w, STAY, STAY, STAY)
    assert w.sheep == (6, 15)
    assert all(term.values()) and not any(trunc.values()) and set(rew.values()) == {1.0}
    assert all(i["success"] and i["outcome"] == "success" for i in info.values())
    assert w.agents == []


@pytest.mark.parametrize(
    "sheep,shepherds,end",
    [
        ((2, 14), [(1, 12), (3, 12), (2, 13)], (2, 15)),  # south border outside the corral
        ((1, 7), [(2, 6), (2, 7), (2, 8)], (0, 7)),  # west border
    ],
)
def test_border_escape_fails(sheep, shepherds, end):
    w = world_at(sheep, shepherds, steps=1, corral=(4, 11))
    _, rew, term, _, info = act(w, STAY, STAY, STAY)
    assert w.sheep == end and all(term.values()) and set(rew.values()) == {0.0}
    assert all(not i["success"] and i["outcome"] == "escape" for i in info.values())


def test_timeout_is_a_truncated_failure_and_steps_pay_the_hybrid_reward():
    w = world_at((7, 7), [(0, 1), (7, 0), (15, 14)], max_steps=2)
    _, rew, term, trunc, _ = act(w, STAY, STAY, STAY)
    assert not any(term.values()) and not any(trunc.values())
    assert rew["shepherd-1"] == pytest.approx(1 / ((1 + 7) * (1 + max(abs(22 / 3 - 7), abs(5 - 7)))))
    _, rew, term, trunc, info = act(w, STAY, STAY, STAY)
    assert all(trunc.values()) and not any(term.values()) and set(rew.values()) == {0.0}
    assert info["shepherd-0"]["outcome"] == "timeout"


def test_joint_team_one_agent_125_actions():
    w = HerdingWorld(team="joint")
    obs, infos = w.reset(seed=3)
    assert w.agents == ["team"] and obs["team"].shape == (30,)
    assert w.action_space("team").n == 125 and infos["team"]["action_mask"].shape == (125,)
    before = list(w.shepherds)
    w.step({"team": 2 * 25 + 3 * 5 + 4})  # E, S, W
    assert w.shepherds == [
        (before[0][0] + 1, before[0][1]),
        (before[1][0], before[1][1] + 1),
        (before[2][0] - 1, before[2][1]),
    ]


def test_determinism():
    def trajectory(seed):
        w, rng = HerdingWorld(), np.random.default_rng(1)
        obs, infos = w.reset(seed=seed)
        out = []
        while w.agents:
            obs, *_ = w.step({a: int(rng.integers(5)) for a in w.agents})
            out.append((w.sheep, tuple(w.shepherds)))
        return out

    assert trajectory(5) == trajectory(5)
    assert trajectory(5) != trajectory(6)


def test_bad_configuration():
    for kw, msg in (
        (dict(team="x"), "team"),
        (dict(corral=(0, 3)), "corral"),
        (dict(max_steps=0), "max_steps"),
        (dict(alert_radius=0), "alert_radius"),
        (dict(sheep_model="wolf"), "sheep_model"),
    ):
        with pytest.raises(ValueError, match=msg):
            HerdingWorld(**kw)


@pytest.mark.slow
def test_baselines_make_it_a_real_game():
    """Over 1,000 trials `falconet baselines herding` gives stay 0%, random 0.1%, NAM hand policy 99.2%; here
    300 trials with margin: staying never wins, random rarely does, the NAM-only hand policy mostly does."""
    assert policies.measure(policies.each(policies.stay_policy), 100)["success"] == 0
    assert policies.measure(policies.each(policies.random_policy), 300)["success"] < 15
    assert policies.measure(policies.each(policies.nam_policy), 300)["success"] >= 240


def test_default_sheep_notices_adjacent_shepherds_only():
    """Default (alert radius 1, fleeing): a shepherd two squares north leaves the sheep grazing; one adjacent
    to the north-west sends it away from it: east and south tie on distance, east is the nearer border."""
    w = world_at((7, 7), [(7, 5), (1, 14), (14, 14)], steps=1)
    act(w, STAY, STAY, STAY)
    assert w.sheep == (7, 7)
    w = world_at((9, 7), [(8, 6), (1, 14), (14, 14)], steps=1)
    act(w, STAY, STAY, STAY)
    assert w.sheep == (10, 7)


def test_fleeing_sheep_runs_directly_away():
    """sheep_model='flee': a lone shepherd due north within reach sends the sheep south (not west, although
    west is the nearer open border), and one due east sends it west."""
    w = world_at((7, 7), [(7, 4), (1, 14), (14, 14)], steps=1, sheep_model="flee", alert_radius=4)
    act(w, STAY, STAY, STAY)
    assert w.sheep == (7, 8)
    w = world_at((7, 7), [(10, 7), (1, 14), (14, 1)], steps=1, sheep_model="flee", alert_radius=4)
    act(w, STAY, STAY, STAY)
    assert w.sheep == (6, 7)


def test_masks_are_shared_read_only_arrays_and_the_joint_mask_is_their_product():
    """Masks come from a cache per pattern, so nobody may write into them; the joint mask is the members'
    masks multiplied out (member 0 most significant)."""
    w = world_at((7, 7), [(0, 5), (7, 6), (8, 8)])
    masks = w.action_masks()
    assert all(not m.flags.writeable for m in masks)
    with pytest.raises(ValueError):
        masks[0][0] = 0
    joint = world_at((7, 7), [(0, 5), (7, 6), (8, 8)], team="joint")
    _, _, _, _, infos = joint.step({"team": 0})
    expected = np.einsum("i,j,k->ijk", *joint.action_masks()).reshape(-1)
    assert infos["team"]["action_mask"].tolist() == expected.tolist()


ENCIRCLE = dict(sheep_model="encircle")


def test_encircling_sheep_ignores_diagonal_shepherds():
    """A shepherd diagonally next to the sheep is on none of its sides: it neither alerts nor blocks."""
    w = world_at((7, 7), [(6, 6), (8, 6), (8, 8)], steps=1, **ENCIRCLE)
    act(w, STAY, STAY, STAY)
    assert w.sheep == (7, 7)


@pytest.mark.parametrize(
    "blocker,ends",
    [
        ((7, 6), {(6, 7)}),  # north: W (7 away) beats E and S (8)
        ((6, 7), {(7, 6)}),  # west: N (7) beats E and S (8)
        ((8, 7), {(7, 6), (6, 7)}),  # east: N and W tie at 7
        ((7, 8), {(7, 6), (6, 7)}),  # south: N and W tie at 7
    ],
)
def test_encircling_sheep_runs_for_its_nearest_open_border(blocker, ends):
    """One shepherd beside the sheep closes that side only; the sheep takes its nearest other border, ties
    broken by the seeded RNG. From the start cell that is never south: alone, a shepherd cannot herd."""
    seen = set()
    for seed in range(20):
        w = HerdingWorld(**ENCIRCLE)
        w.reset(seed=seed)
        w.sheep, w.shepherds, w.steps = (7, 7), [blocker, (1, 14), (14, 14)], 1
        act(w, STAY, STAY, STAY)
        seen.add(w.sheep)
    assert seen == ends


def test_encircling_sheep_sides_follow_the_larger_offset():
    """With alert radius 4, a shepherd at (+1, -3) is on the north side only (the sheep goes west, not south
    or east); one at (+2, -2) is on no side (the sheep grazes)."""
    w = world_at((7, 7), [(8, 4), (1, 14), (14, 14)], steps=1, alert_radius=4, **ENCIRCLE)
    act(w, STAY, STAY, STAY)
    assert w.sheep == (6, 7)
    w = world_at((7, 7), [(9, 5), (1, 14), (14, 14)], steps=1, alert_radius=4, **ENCIRCLE)
    act(w, STAY, STAY, STAY)
    assert w.sheep == (7, 7)


def test_encircled_sheep_walks_south_and_a_pushed_one_keeps_going():
    """Shepherds west, north and east of the sheep leave it only the south; two rows lower, south is its
    nearest border and one shepherd north of it is enough."""
    w = world_at((7, 7), [(6, 7), (7, 6), (8, 7)], steps=1, **ENCIRCLE)
    act(w, STAY, STAY, STAY)
    assert w.sheep == (7, 8)
    w = world_at((7, 9), [(7, 8), (1, 1), (14, 1)], steps=1, **ENCIRCLE)
    act(w, STAY, STAY, STAY)
    assert w.sheep == (7, 10)


def test_progress_reward_is_the_flock_potential_difference():
    """progress=w adds Phi(s') - Phi(s), Phi = -w (the sheep's distance to the corral) / 15, to every shepherd's
    per-step reward; hybrid weighs the hybrid reward (0: progress alone)."""
    cells = [(6, 7), (7, 6), (8, 7)]
    _, plain, *_ = act(world_at((7, 7), cells, steps=1, **ENCIRCLE), STAY, STAY, STAY)
    _, shaped, *_ = act(world_at((7, 7), cells, steps=1, progress=15.0, **ENCIRCLE), STAY, STAY, STAY)
    _, alone, *_ = act(world_at((7, 7), cells, steps=1, progress=15.0, hybrid=0.0, **ENCIRCLE), STAY, STAY, STAY)
    for agent in SHEPHERDS:  # the sheep walks from (7, 7) to (7, 8): 8 rows from the corral to 7
        assert alone[agent] == pytest.approx(1.0) and shaped[agent] == pytest.approx(plain[agent] + 1.0)
    with pytest.raises(ValueError, match="progress"):
        HerdingWorld(progress=-1.0)


def test_hybrid_potential_pays_the_change_of_the_hybrid_reward():
    """hybrid_potential=u adds u (h(s') - h(s)) to each shepherd's per-step reward, h its hybrid reward: with
    hybrid=0 a team that keeps its place beside a sheep that stays earns 0, and one whose sheep walks off earns
    the (negative) change."""
    cells = [(6, 7), (7, 6), (8, 7)]
    held = hybrid_rewards_each(cells, [(7, 7)] * 3)
    _, plain, *_ = act(world_at((7, 7), cells, steps=1, **ENCIRCLE), STAY, STAY, STAY)  # the sheep walks south
    _, shaped, *_ = act(
        world_at((7, 7), cells, steps=1, hybrid=0.0, hybrid_potential=2.0, **ENCIRCLE), STAY, STAY, STAY
    )
    _, kept, *_ = act(world_at((7, 7), cells, steps=0, hybrid=0.0, hybrid_potential=2.0, **ENCIRCLE), STAY, STAY, STAY)
    for i, agent in enumerate(SHEPHERDS):
        assert plain[agent] < held[i]
        assert shaped[agent] == pytest.approx(2.0 * (plain[agent] - held[i]))
        assert kept[agent] == 0.0
    with pytest.raises(ValueError, match="hybrid_potential"):
        HerdingWorld(hybrid_potential=-1.0)


def test_encircling_sheep_needs_the_team():
    """On fixed seeds 20,000 on (1,000 trials each in docs/worlds.md): the hand-written team policy wins
    almost always; random shepherds, and one shepherd alone (full information, or its team side) never."""
    assert policies.measure(policies.team_policy, 100, first_seed=20_000, **ENCIRCLE)["success"] >= 95
    assert policies.measure(policies.each(policies.random_policy), 100, first_seed=20_000, **ENCIRCLE)["success"] <= 2
    for i in range(3):
        lone = policies.measure(policies.lone_herder(i), 50, first_seed=20_000, **ENCIRCLE)
        side = policies.measure(policies.alone(i, policies.side_policy(policies.SIDES[i])), 50, 20_000, **ENCIRCLE)
        assert lone["success"] + side["success"] <= 5


def test_side_state_appends_own_side_and_the_sides_team_mates_close():
    """side_state: after the 21 NAM (or CAT) floats, the shepherd's side of the sheep (N, E, S, W, by the larger
    offset component at any distance, none on a diagonal) and the sides that other shepherds within the alert
    radius close; off by default."""
    assert HerdingWorld(sheep_model="encircle").observation_space("shepherd-0").shape == (21,)
    for team in ("nam", "cat"):
        w = world_at((7, 7), [(6, 7), (7, 6), (9, 9)], sheep_model="encircle", side_state=True, team=team)
        obs = w.observations()
        assert w.observation_space("shepherd-0").shape == obs["shepherd-0"].shape == (29,)
        plain = world_at((7, 7), [(6, 7), (7, 6), (9, 9)], sheep_model="encircle", team=team).observations()
        np.testing.assert_array_equal(obs["shepherd-1"][:21], plain["shepherd-1"])
        np.testing.assert_array_equal(obs["shepherd-0"][21:], [0, 0, 0, 1, 1, 0, 0, 0])  # west; north closed
        np.testing.assert_array_equal(obs["shepherd-1"][21:], [1, 0, 0, 0, 0, 0, 0, 1])  # north; west closed
        np.testing.assert_array_equal(obs["shepherd-2"][21:], [0, 0, 0, 0, 1, 0, 0, 1])  # diagonal, far
    far = world_at((7, 7), [(0, 9), (7, 0), (15, 7)], sheep_model="encircle", side_state=True).observations()
    assert [list(far[a][21:25]) for a in SHEPHERDS] == [[0, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0]]
    assert all(far[a][25:].sum() == 0 for a in SHEPHERDS)  # nobody within the alert radius
    assert HerdingWorld(team="joint", side_state=True).observation_space("team").shape == (30,)


def _shared_side_policy(obs, mask, rng, see_team=True):
    """One policy for every shepherd on its NAM + side_state floats: keep its own side of the sheep if no
    team-mate closes it, else walk to the nearest of west, north and east that is still open."""
    side, closed = obs[21:25], obs[25:29] if see_team else np.zeros(4)
    (x, y), _ = policies._offset(obs)
    mine = int(np.argmax(side)) if side.any() else None
    free = [s for s in (3, 0, 1) if not closed[s]]  # indices into N, E, S, W
    if not free:
        return STAY
    target = mine if mine in free else min(free, key=lambda s: abs(x - WAYS[s][0]) + abs(y - WAYS[s][1]))
    return policies.side_policy(WAYS[target])(obs, mask, rng)


def test_side_state_lets_one_shared_policy_encircle():
    """With side_state, one hand-written policy shared by the three shepherds herds the encircling sheep
    (measured 100% of 300 trials); blind to the sides its team-mates close, the same policy loses often
    (63%): the roles swap when the sheep walks past the first shepherd to arrive."""
    rng = np.random.default_rng(0)
    w = HerdingWorld(sheep_model="encircle", side_state=True)

    def wins(see_team):
        won = 0
        for seed in range(10_000, 10_100):
            obs, infos = w.reset(seed=seed)
            while w.agents:
                moves = {a: _shared_side_policy(obs[a], infos[a]["action_mask"], rng, see_team) for a in w.agents}
                obs, _, _, _, infos = w.step(moves)
            won += infos["shepherd-0"]["success"]
        return won / 100

    assert wins(see_team=True) >= 0.95
    assert wins(see_team=False) <= 0.85


# ------------------------------------------------------------------ ego frames (option frame)


@pytest.mark.parametrize("home", [0, 1, 2])
def test_ego_frame_is_a_bijection_with_the_home_border_behind(home):
    """Each ego frame permutes the four ways and the eight bearings; the home border (W, N, E) is ego north
    and the corral side ego west for the west and east shepherds, ego south for the north one."""
    ways = [to_ego(home, step) for step in WAYS]
    assert sorted(ways) == sorted(WAYS)
    assert sorted(to_ego(home, d) for d in DIRECTIONS) == sorted(DIRECTIONS)
    assert to_ego(home, ((-1, 0), (0, -1), (1, 0))[home]) == (0, -1)
    assert to_ego(home, (0, 1)) == ((-1, 0), (0, 1), (-1, 0))[home]
    moves = _ego_moves(home)
    assert moves[0] == 0 and sorted(moves) == [0, 1, 2, 3, 4]
    assert all(to_ego(home, MOVES[moves[a]]) == MOVES[a] for a in range(5))


def test_ego_actions_move_each_shepherd_in_its_frame():
    """Ego forward (S) is east for the west shepherd, south for the north one, west for the east one; ego
    east is north for the side shepherds (the east frame is mirrored)."""
    w = world_at((7, 7), [(2, 5), (9, 2), (13, 10)], frame="ego")
    act(w, S, S, S)
    assert w.shepherds == [(3, 5), (9, 3), (12, 10)]
    act(w, E, E, E)
    assert w.shepherds == [(3, 4), (10, 3), (12, 9)]


def test_ego_frames_of_a_bigger_team_follow_the_home_border():
    """With 6 shepherds, shepherd i has the frame of border i % 3: ego forward is E, S, W, E, S, W."""
    w = HerdingWorld(shepherds=6, frame="ego")
    w.reset(seed=0)
    start = list(w.shepherds)
    w.step(dict.fromkeys(w.agents, S))
    assert [(x - x0, y - y0) for (x, y), (x0, y0) in zip(w.shepherds, start)] == [(1, 0), (0, 1), (-1, 0)] * 2


def test_ego_masks_and_states_are_the_world_ones_turned():
    """A shepherd on its home border cannot step back (ego N); three shepherds on the W, N and E sides of the
    sheep see it straight ahead, and the west and east ones, mirror images, see the same state."""
    w = world_at((7, 7), [(0, 5), (9, 0), (15, 10)], frame="ego")
    for agent, info in w._infos().items():
        assert info["action_mask"][N] == 0 and info["action_mask"][S] == 1, agent
    w = world_at((7, 7), [(6, 7), (7, 6), (8, 7)], frame="ego", sheep_model="encircle")
    ego, world = w.observations(), world_at((7, 7), [(6, 7), (7, 6), (8, 7)], sheep_model="encircle").observations()
    for agent in SHEPHERDS:
        assert np.argmax(ego[agent][2:10]) == 4 and ego[agent][0] == world[agent][0]  # the sheep ego south
        assert sorted(ego[agent]) == sorted(world[agent])
    np.testing.assert_array_equal(ego["shepherd-0"], ego["shepherd-2"])
    np.testing.assert_array_equal(ego["shepherd-1"], world["shepherd-1"])  # the north frame is the world's
    side = world_at((7, 7), [(6, 7), (7, 6), (8, 7)], frame="ego", sheep_model="encircle", side_state=True)
    sides = side.observations()
    for agent in SHEPHERDS:  # each on its own ego-north side
        assert list(sides[agent][21:25]) == [1, 0, 0, 0]
    # closed by team-mates: the north shepherd's W and E; for the side ones ego E (world N) and S (the far side)
    assert list(sides["shepherd-1"][25:]) == [0, 1, 0, 1]
    assert list(sides["shepherd-0"][25:]) == list(sides["shepherd-2"][25:]) == [0, 1, 1, 0]
    joint = world_at((7, 7), [(6, 7), (7, 6), (8, 7)], team="joint", frame="ego").observations()["team"]
    assert [int(np.argmax(joint[10 * j + 2 : 10 * j + 10])) for j in range(3)] == [4, 4, 4]


def test_one_shared_policy_herds_in_ego_frames():
    """ego_policy played by every shepherd in its ego frame herds the encircling sheep (1,000 of 1,000 trials
    in docs/worlds.md); in the world frame the same policy (everyone takes the north side) never does."""
    ego = policies.measure(policies.each(policies.ego_policy), 100, 20_000, sheep_model="encircle", frame="ego")
    world = policies.measure(policies.each(policies.ego_policy), 100, 20_000, sheep_model="encircle")
    assert ego["success"] >= 95 and world["success"] <= 5
    with pytest.raises(ValueError, match="frame"):
        HerdingWorld(frame="mine")


# ------------------------------------------------------------------ team weight (option team_weight)


@pytest.mark.parametrize("team,frame", [("nam", "world"), ("cat", "world"), ("nam", "ego")])
def test_team_weight_scales_exactly_the_team_part(team, frame):
    """team_weight 1 is today's state bit for bit; W scales the team part [10:21] by W and leaves the target
    part [0:10] and the side state as they are (in ego frames too); W 0 drops the team-mates."""
    cells = [(6, 7), (7, 6), (9, 8)]
    plain = world_at((7, 7), cells, team=team, frame=frame, side_state=True).observations()
    same = world_at((7, 7), cells, team=team, frame=frame, side_state=True, team_weight=1.0).observations()
    for w in (0.0, 0.25, 0.5):
        scaled = world_at((7, 7), cells, team=team, frame=frame, side_state=True, team_weight=w).observations()
        for agent in SHEPHERDS:
            np.testing.assert_array_equal(same[agent], plain[agent])
            np.testing.assert_array_equal(scaled[agent][:10], plain[agent][:10])
            np.testing.assert_array_equal(scaled[agent][10:21], w * plain[agent][10:21])
            np.testing.assert_array_equal(scaled[agent][21:], plain[agent][21:])
            assert plain[agent][10:21].sum() > 0


def test_team_weight_is_checked():
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="team_weight"):
            HerdingWorld(team_weight=bad)
    with pytest.raises(ValueError, match="team_weight"):
        HerdingWorld(team="joint", team_weight=0.5)


# ------------------------------------------------------------------ bigger worlds: shepherds, sheep, size


@pytest.mark.parametrize("shepherds,size", [(3, 16), (8, 16), (12, 32), (32, 48), (32, 13)])
def test_start_positions_of_bigger_teams(shepherds, size):
    """Shepherd i starts on the west, north or east border (i % 3), each in its own equal stretch of the border
    (corners excluded), all on distinct cells; the ids are shepherd-0.. in order."""
    w = HerdingWorld(shepherds=shepherds, size=size)
    assert w.possible_agents == [f"shepherd-{i}" for i in range(shepherds)]
    starts = set()
    for seed in range(10):
        w.reset(seed=seed)
        assert len(set(w.shepherds)) == shepherds
        for i, (x, y) in enumerate(w.shepherds):
            border, along = [(x == 0, y), (y == 0, x), (x == size - 1, y)][i % 3]
            assert border and 1 <= along <= size - 2
            on_border = [j for j in range(shepherds) if j % 3 == i % 3]
            k, m = on_border.index(i), len(on_border)
            assert 1 + k * (size - 2) // m <= along < 1 + (k + 1) * (size - 2) // m
        starts.add(tuple(w.shepherds))
    assert len(starts) > 1  # seeded, not fixed


def test_corral_and_step_limit_scale_with_the_size():
    assert HerdingWorld().corral == (4, 11) and HerdingWorld().max_steps == 60
    assert HerdingWorld(size=32).corral == (8, 23) and HerdingWorld(size=32).max_steps == 120
    assert HerdingWorld(size=64).corral == (16, 47) and HerdingWorld(size=64, max_steps=9).max_steps == 9


def test_several_sheep_start_apart_in_the_middle():
    w = HerdingWorld(shepherds=6, sheep=8, size=32)
    for seed in range(10):
        w.reset(seed=seed)
        assert w.flock[0] == (15, 15) and len(set(w.flock)) == 8 and w.fate == [None] * 8
        assert all(8 <= x < 24 and 8 <= y < 24 for x, y in w.flock)


def flock_at(flock, shepherds, steps=0, **kw) -> HerdingWorld:
    w = HerdingWorld(sheep=len(flock), shepherds=len(shepherds), **kw)
    w.reset(seed=0)
    w.flock, w.shepherds, w.steps = list(flock), list(shepherds), steps
    return w


def test_each_sheep_is_corralled_and_leaves_the_field():
    """A sheep in the corral leaves the field (no obstacle, not drawn as on the field) and the trial goes on;
    it ends when no sheep is left, with the fraction corralled as every shepherd's reward; success only when
    every sheep is in."""
    flock = [(6, 14), (10, 14)]
    w = flock_at(flock, [(6, 13), (0, 3), (15, 3)], steps=1)  # a shepherd north of the first sheep only
    _, rew, term, trunc, info = w.step(dict.fromkeys(w.agents, STAY))
    assert w.fate == ["corral", None] and w.flock[0] == (6, 15) and w.on_field() == [(10, 14)]
    assert not any(term.values()) and "score" not in info["shepherd-0"]
    assert w.action_masks()[0][S] == 1  # the corralled sheep's old cell is free
    w.shepherds[0] = (10, 13)  # now push the second one out of the corral's way: east of it
    w.shepherds[1] = (9, 14)
    w.steps = 1
    _, rew, term, trunc, info = w.step(dict.fromkeys(w.agents, STAY))
    assert w.fate == ["corral", "corral"] and all(term.values()) and set(rew.values()) == {1.0}
    assert info["shepherd-2"]["success"] and info["shepherd-2"]["score"] == 1.0


def test_a_trial_with_one_sheep_lost_pays_the_fraction():
    w = flock_at([(6, 14), (1, 7)], [(6, 13), (2, 7), (15, 3)], steps=1)
    _, rew, term, _, info = w.step(dict.fromkeys(w.agents, STAY))
    assert w.fate == ["corral", "escape"] and all(term.values()) and set(rew.values()) == {0.5}
    assert not info["shepherd-0"]["success"] and info["shepherd-0"]["outcome"] == "escape"
    assert info["shepherd-0"]["score"] == 0.5
    w = flock_at([(6, 14), (7, 7)], [(6, 13), (0, 3), (15, 3)], steps=1, max_steps=2)
    _, rew, _, trunc, info = w.step(dict.fromkeys(w.agents, STAY))
    assert all(trunc.values()) and set(rew.values()) == {0.5} and info["shepherd-1"]["outcome"] == "timeout"


def test_a_trial_success_is_the_fraction_corralled():
    """The runners count a trial's success as the mean of its agents' score (world_server.domains.score):
    herding's fraction of the sheep corralled; a world without a score counts success as 1 and 0."""
    from world_server.domains import score

    w = flock_at([(6, 14), (1, 7)], [(6, 13), (2, 7), (15, 3)], steps=1)
    *_, info = w.step(dict.fromkeys(w.agents, STAY))
    assert score(info["shepherd-1"]) == 0.5
    assert score({"success": True}) == 1.0 and score({"success": False}) == score({}) == 0.0


def test_a_sheep_is_an_obstacle_to_sheep_and_shepherds():
    """The flock's cells are masked for shepherds; a sheep does not step into another sheep's cell. Sheep move
    in index order: the first, closed in on three sides with the second south of it, stays; the second then
    takes its way south."""
    w = flock_at([(7, 7), (7, 8)], [(6, 7), (7, 6), (8, 7), (6, 8)], steps=1, sheep_model="nearest")
    assert w.action_masks()[3][E] == 0  # (7, 8) holds the second sheep
    w.step(dict.fromkeys(w.agents, STAY))
    assert w.flock == [(7, 7), (7, 9)]
    alone = world_at((7, 7), [(6, 7), (7, 6), (8, 7)], steps=1, sheep_model="nearest")
    alone.step(dict.fromkeys(alone.agents, STAY))
    assert alone.sheep == (7, 8)


def test_each_shepherd_senses_its_nearest_sheep_on_the_field():
    w = flock_at([(3, 3), (11, 3)], [(2, 3), (12, 3), (7, 0)])
    assert w.targets() == ((3, 3), (11, 3), (3, 3))  # the third is 4 from both: the lower index
    obs = w.observations()
    assert obs["shepherd-0"][0] == obs["shepherd-1"][0] == 0.5  # each is next to its own sheep
    assert obs["shepherd-0"][2 + 2] == 1 and obs["shepherd-1"][2 + 6] == 1  # bearings E and W
    assert obs["shepherd-0"].shape == obs["shepherd-2"].shape == (21,)
    w.fate[0] = "corral"
    assert w.targets() == ((11, 3),) * 3


def test_many_shepherds_keep_the_state_size_and_joint_is_limited():
    for team in ("nam", "cat"):
        w = HerdingWorld(team=team, shepherds=32, sheep=4, size=48)
        obs, infos = w.reset(seed=1)
        assert len(obs) == 32 and all(o.shape == (21,) for o in obs.values())
    joint = HerdingWorld(team="joint", shepherds=4)
    obs, infos = joint.reset(seed=0)
    assert obs["team"].shape == (40,) and infos["team"]["action_mask"].shape == (625,)
    with pytest.raises(ValueError, match=r"team=joint takes shepherds <= 4"):
        HerdingWorld(team="joint", shepherds=5)


@pytest.mark.parametrize(
    "kw,message",
    [
        (dict(shepherds=2), r"shepherds must be in 3\.\.32"),
        (dict(shepherds=33), r"shepherds must be in 3\.\.32"),
        (dict(sheep=0), r"sheep must be in 1\.\.8"),
        (dict(sheep=9), r"sheep must be in 1\.\.8"),
        (dict(size=65), r"size must be in 8\.\.64"),
        (dict(size=8, shepherds=32), r"size must be >= 13 for 32 shepherds"),
    ],
)
def test_bad_team_and_field_sizes(kw, message):
    with pytest.raises(ValueError, match=message):
        HerdingWorld(**kw)


def test_options_parse_from_the_command_line():
    from launch.config import parse_option

    assert parse_option("herding", "shepherds=12") == ("shepherds", 12)
    assert parse_option("herding", "sheep=2") == ("sheep", 2)
    assert parse_option("herding", "size=32") == ("size", 32)
    assert parse_option("herding", "corral=3,9") == ("corral", (3, 9))


def test_hand_policies_herd_several_sheep():
    """Each shepherd on its nearest sheep: 12 shepherds playing the fleeing sheep's nam_policy corral most of 2
    sheep on a 32 field (measured 98 of 100 in 50 trials); random shepherds hardly any."""
    big = dict(shepherds=12, sheep=2, size=32)
    assert policies.measure(policies.each(policies.nam_policy), 20, **big)["corralled"] >= 30
    assert policies.measure(policies.each(policies.random_policy), 20, **big)["corralled"] <= 4
