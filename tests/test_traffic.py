"""TrafficWorld rules, sensing and baselines on hand-built positions.

Default map (x to the east, y to the south):
    ..1#######2..      y=0   cities 1 (2,0), 2 (10,0)
    ..#.......#..
    4###########5      y=2   cities 4 (0,2), 5 (12,2); junctions (2,2), (4,2), (10,2)
    ..#.#.....#..
    ..####3####..      y=4   city 3 (6,4); junction (4,4)
    ....#........
    ....6........      y=6   city 6 (4,6)
Actions: 0 stay, 1 N1, 2 E1, 3 S1, 4 W1, 5 N2, 6 E2, 7 S2, 8 W2.
"""

import numpy as np
import pytest

from world_server.domains import make
from world_server.domains.traffic import OBS_DIM, TrafficWorld
from world_server.domains.traffic_policies import make_policy, play
from world_server.sensing import nam_state

STAY, N1, E1, S1, W1, N2, E2, S2, W2 = range(9)

SMALL_MAP = "1#2#3\n#.#.#\n4#5#6\n"


def world_at(pos: dict, visited: dict | None = None, max_steps: int = 30, **options) -> TrafficWorld:
    """A world reset and then arranged by hand: only the vehicles in `pos` are on the road."""
    w = TrafficWorld(max_steps=max_steps, **options)
    w.reset(seed=0)
    w.agents = list(pos)
    w.pos.update(pos)
    for agent, cities in (visited or {}).items():
        w.visited[agent] = set(cities)
    return w


def step(w: TrafficWorld, **actions):
    return w.step(actions)


# ----------------------------------------------------------------------------------------------- moves


@pytest.mark.parametrize("action,end", [(STAY, (5, 0)), (E1, (6, 0)), (E2, (7, 0)), (W1, (4, 0)), (W2, (3, 0))])
def test_moves_at_speed_0_1_2(action, end):
    w = world_at({"A": (5, 0)})
    step(w, A=action)
    assert w.pos["A"] == end


def test_road_masks():
    w = world_at({"A": (5, 0)})
    assert w.map.masks[(5, 0)].tolist() == [1, 0, 1, 0, 1, 0, 1, 0, 1]  # top row: E/W only
    assert w.map.masks[(2, 1)].tolist() == [1, 1, 0, 1, 0, 0, 0, 1, 0]  # N2 would leave the map
    assert w.map.masks[(4, 4)].tolist() == [1] * 9  # the four-way junction
    assert w.map.masks[(10, 4)].tolist() == [1, 1, 0, 0, 1, 1, 0, 0, 1]  # the ring's bottom-right corner
    _, _, _, _, infos = step(w, A=STAY)
    assert infos["A"]["action_mask"].tolist() == w.map.masks[(5, 0)].tolist()


def test_speed_2_needs_a_road_middle_square(tmp_path):
    """(2, 3) -> (4, 3) is two squares east onto road, but (3, 3) is empty; the same on a custom map, where
    (1, 0) -> (1, 2) has the empty (1, 1) in between."""
    assert TrafficWorld().map.masks[(2, 3)].tolist() == [1, 1, 0, 1, 0, 1, 0, 0, 0]
    path = tmp_path / "small.txt"
    path.write_text(SMALL_MAP)
    w = TrafficWorld(map_path=str(path))
    assert w.map.masks[(1, 0)].tolist() == [1, 0, 1, 0, 1, 0, 1, 0, 0]
    assert w.map.masks[(0, 1)][E2] == 0 and w.map.masks[(0, 1)][S1] == 1


def test_masked_action_is_stay_and_out_of_range_is_an_error():
    w = world_at({"A": (5, 0)})
    step(w, A=N1)
    assert w.pos["A"] == (5, 0)
    with pytest.raises(ValueError, match="out of range"):
        step(w, A=9)
    with pytest.raises(ValueError, match="no action for A"):
        w.step({})


# ------------------------------------------------------------------------------------------ collisions


def assert_collided(infos, rewards, terms, *agents):
    for a in agents:
        assert terms[a] and rewards[a] == 0.0
        assert not infos[a]["success"] and infos[a]["outcome"] == "collision"


@pytest.mark.parametrize(
    "a_pos,a_act,b_pos,b_act",
    [
        ((4, 0), E1, (6, 0), W1),  # head-on into the same square (a)
        ((3, 0), E2, (7, 0), W2),  # head-on at speed 2 into the same square (a)
        ((4, 0), E1, (5, 0), STAY),  # running into a standing vehicle (a)
        ((4, 0), E2, (5, 0), STAY),  # driving through a standing vehicle at half-step (b)
        ((4, 0), E2, (6, 0), W2),  # both on (5, 0) at half-step (b)
        ((4, 0), E1, (5, 0), W1),  # swapping squares (c)
        ((4, 0), E2, (5, 0), W1),  # passing through each other on edge (4,0)-(5,0) (c)
        ((4, 0), E2, (5, 0), W2),  # passing through each other at speed 2 (c)
        ((3, 4), E2, (4, 3), S2),  # crossing the junction (4, 4) at half-step (b)
        ((4, 0), E2, (5, 0), E1),  # catching up into the same square (a)
    ],
)
def test_collisions(a_pos, a_act, b_pos, b_act):
    w = world_at({"A": a_pos, "B": b_pos, "C": (8, 4)})
    _, rewards, terms, _, infos = step(w, A=a_act, B=b_act, C=STAY)
    assert_collided(infos, rewards, terms, "A", "B")
    assert w.agents == ["C"] and not terms["C"]


@pytest.mark.parametrize(
    "a_pos,a_act,b_pos,b_act",
    [
        ((4, 0), E1, (5, 0), E1),  # following closely
        ((4, 0), E2, (5, 0), E2),  # following closely at speed 2
        ((3, 4), E2, (4, 5), N1),  # A is on the junction (4, 4) at half-step, B only reaches it at the end
        ((3, 4), E2, (4, 4), N1),  # B has just left the junction when A crosses it at half-step
        ((9, 0), E1, (10, 1), N1),  # both arrive in city 2
        ((5, 4), E2, (6, 4), STAY),  # A drives through city 3 where B waits
        ((6, 4), W1, (6, 4), E1),  # both leave city 3, in opposite directions
    ],
)
def test_no_collision(a_pos, a_act, b_pos, b_act):
    w = world_at({"A": a_pos, "B": b_pos})
    _, _, terms, _, _ = step(w, A=a_act, B=b_act)
    assert not terms["A"] and not terms["B"] and w.agents == ["A", "B"]


def test_swap_next_to_a_city_collides():
    """The road is single-lane right up to the city: leaving it while another enters on that road collides."""
    w = world_at({"A": (10, 0), "B": (9, 0)})
    _, rewards, terms, _, infos = step(w, A=W1, B=E1)
    assert_collided(infos, rewards, terms, "A", "B")


def test_three_way_collision_at_a_junction():
    w = world_at({"A": (3, 4), "B": (5, 4), "C": (4, 3), "D": (8, 4)})
    _, rewards, terms, _, infos = step(w, A=E1, B=W1, C=S1, D=STAY)
    assert_collided(infos, rewards, terms, "A", "B", "C")
    assert w.agents == ["D"]


def test_crashed_vehicles_leave_the_road():
    w = world_at({"A": (4, 0), "B": (6, 0), "C": (3, 0)})
    step(w, A=E1, B=W1, C=STAY)
    _, _, terms, _, _ = step(w, C=E2)  # onto the crash square (5, 0): nobody is there any more
    assert w.pos["C"] == (5, 0) and not terms["C"] and w.agents == ["C"]


# --------------------------------------------------------------------------------------------- targets


def test_visit_first_target_then_the_other():
    """A (targets 2, 3) arrives at city 2; its current target becomes 3, 8 squares away."""
    w = world_at({"A": (9, 0)})
    _, rewards, terms, _, _ = step(w, A=E1)
    assert w.visited["A"] == {2} and w.current_target("A") == 3
    assert rewards["A"] == pytest.approx(1 / 9) and not terms["A"]


def test_targets_in_either_order_and_success():
    w = world_at({"A": (7, 4), "B": (4, 0)})
    step(w, A=W1, B=STAY)
    assert w.visited["A"] == {3} and w.current_target("A") == 2
    w.pos["A"] = (9, 0)
    _, rewards, terms, truncs, infos = step(w, A=E1, B=STAY)
    assert terms["A"] and not truncs["A"] and rewards["A"] == 1.0
    assert infos["A"]["success"] and infos["A"]["outcome"] == "success"
    assert w.agents == ["B"] and not terms["B"]


def test_passing_through_a_target_does_not_visit_it():
    w = world_at({"A": (5, 4)})
    step(w, A=E2)
    assert w.pos["A"] == (7, 4) and w.visited["A"] == set()


def test_current_target_is_the_nearest_unvisited():
    w = world_at({"A": (9, 4), "B": (10, 0), "C": (6, 4), "D": (0, 2)})
    assert w.current_target("A") == 3  # 3 squares to city 3, 5 to city 2
    w.pos["A"] = (3, 0)
    assert w.current_target("A") == 2  # 7 to city 2, 9 to city 3
    w.pos["A"] = (2, 0)
    assert w.current_target("A") == 2  # 8 and 8 from city 1: the first-listed target
    assert w.current_target("B") == 3  # 8 and 8: first-listed, clockwise round the ring
    assert w.current_target("C") == 1
    assert w.current_target("D") == 6  # 8 to city 6, 12 to city 5
    w.visited["D"] = {6}
    assert w.current_target("D") == 5


def test_reward_is_inverse_road_distance():
    w = world_at({"D": (0, 2)})
    _, rewards, _, _, _ = step(w, D=E1)  # (1, 2): 7 squares to city 6
    assert rewards["D"] == pytest.approx(1 / 8)


def test_collision_on_the_last_target_is_a_collision():
    w = world_at({"A": (9, 0), "B": (10, 0)}, visited={"A": {3}})
    _, rewards, terms, _, infos = step(w, A=E1, B=W1)
    assert_collided(infos, rewards, terms, "A", "B")
    assert w.visited["A"] == {3}


def test_timeout_is_a_truncated_failure():
    w = TrafficWorld(max_steps=2)
    w.reset(seed=0)
    _, _, terms, truncs, _ = w.step({a: STAY for a in w.agents})
    assert not any(terms.values()) and not any(truncs.values())
    _, rewards, terms, truncs, infos = w.step({a: STAY for a in w.agents})
    for a in "ABCD":
        assert truncs[a] and not terms[a] and rewards[a] == 0.0
        assert not infos[a]["success"] and infos[a]["outcome"] == "timeout"
    assert w.agents == []
    with pytest.raises(RuntimeError):
        w.step({})


# --------------------------------------------------------------------------------------------- sensing


def test_observation_layout():
    """A at (6, 0), current target city 2 at (10, 0), 4 squares east (within sigma = 5). B at (10, 2) and D at
    (4, 2) are within Chebyshev 4, C at (12, 2) is not; the centre of B and D relative to A is (1, 2)."""
    w = world_at({"A": (6, 0), "B": (10, 2), "C": (12, 2), "D": (4, 2)})
    obs = w.observe("A")
    assert obs.shape == (OBS_DIM,) == (25,)
    assert obs[0] == pytest.approx(1 / 5) and obs[1] == pytest.approx(4 / 5)
    assert obs[2:10].tolist() == [0, 0, 1, 0, 0, 0, 0, 0]  # target due east
    assert obs[10] == pytest.approx(1 / 3) and obs[11] == pytest.approx(2 / 3)
    assert obs[12:21].tolist() == [0, 0, 0, 0, 0, 0, 0, 1, 0]  # A is NW of the centre
    assert obs[21:].tolist() == [0, 1, 0, 1]  # road E and W
    expected = nam_state(0, np.array([(6, 0), (10, 2), (12, 2), (4, 2)]), (10, 0), 5.0, 0.001)
    assert np.array_equal(obs[:21], expected)
    assert w.observation_space("A").contains(obs)


def test_far_target_and_no_neighbour_give_epsilon():
    w = world_at({"A": (2, 0), "C": (12, 2)})
    obs = w.observe("A")
    assert obs[0] == pytest.approx(0.001) and obs[10] == pytest.approx(0.001)
    assert obs[12:21].sum() == 0 and obs[21:].tolist() == [0, 1, 1, 0]


def test_vehicles_that_ended_are_not_neighbours():
    w = world_at({"A": (9, 0), "B": (8, 0)}, visited={"A": {3}})
    obs, _, terms, _, _ = step(w, A=E1, B=STAY)
    assert terms["A"] and obs["B"][10] == pytest.approx(0.001)


# ----------------------------------------------------------------------------------- teams, maps, config


def test_seed_is_unused_and_trajectories_repeat():
    """The world has no randomness: any seed gives the same start, and the same actions the same trial."""

    def trajectory(seed: int) -> list:
        w = TrafficWorld()
        obs, _ = w.reset(seed=seed)
        rng = np.random.default_rng(123)
        out = [sorted((a, o.tolist()) for a, o in obs.items())]
        while w.agents:
            acts = {a: int(rng.choice(np.flatnonzero(w.map.masks[w.pos[a]]))) for a in w.agents}
            obs, rewards, terms, truncs, infos = w.step(acts)
            out.append(
                (
                    sorted((a, o.tolist()) for a, o in obs.items()),
                    rewards,
                    terms,
                    truncs,
                    {a: i.get("outcome") for a, i in infos.items()},
                )
            )
        return out

    first = trajectory(1)
    assert len(first) > 2
    assert trajectory(1) == first == trajectory(2)


@pytest.mark.parametrize("vehicles,agents", [(3, "ABC"), (4, "ABCD"), (6, "ABCDEF")])
def test_team_sizes(vehicles, agents):
    w = make("traffic", vehicles=vehicles)
    obs, infos = w.reset(seed=0)
    assert w.possible_agents == list(agents) == w.agents == list(obs) == list(infos)
    assert [w.pos[a] for a in agents] == [w.map.cities[k] for k in range(1, vehicles + 1)]
    outcomes = play(w, "avoiding", 0)
    assert sorted(outcomes) == list(agents)


def test_custom_map_from_a_file(tmp_path):
    path = tmp_path / "small.txt"
    path.write_text(SMALL_MAP)
    w = TrafficWorld(map_path=str(path), vehicles=3)
    w.reset()
    assert w.map.cities == {1: (0, 0), 2: (2, 0), 3: (4, 0), 4: (0, 2), 5: (2, 2), 6: (4, 2)}
    assert w.map.dist[3][(0, 0)] == 4 and w.current_target("A") == 2
    _, rewards, _, _, _ = w.step({"A": E2, "B": STAY, "C": STAY})
    assert w.visited["A"] == {2} and rewards["A"] == pytest.approx(1 / 3)


@pytest.mark.parametrize(
    "text,message",
    [
        ("1#2#3\n#.#.#\n4#6##\n", "missing city 5"),
        ("1#2#3\n#.x.#\n4#5#6\n", "unknown character 'x'"),
        ("1#2#3\n#.#.#\n4#5#7\n", "missing city 6"),
        ("1#2#3\n#.#.#\n4#5#A\n", "unknown character 'A'"),
        ("1#2##\n", "at least 3 cities"),
        ("1#2#3#4#5#6#7#8#9#b\n", "missing city a"),
        ("1#2#3\n#.#.#\n4#5#1\n", "city 1 appears twice"),
        ("1#2#3\n#.#\n4#5#6\n", "same length"),
        ("1#2#3\n#.#..\n4#5.6\n", "no road from city 1 to city 6"),
        ("\n\n", "empty"),
    ],
)
def test_bad_maps_are_rejected(tmp_path, text, message):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        TrafficWorld(map_path=str(path))


@pytest.mark.parametrize(
    "options,message",
    [
        ({"vehicles": 0}, "vehicles"),
        ({"vehicles": 7}, "vehicles"),
        ({"vehicles": 2.5}, "vehicles"),
        ({"max_steps": 0}, "max_steps"),
        ({"sigma": 0}, "sigma"),
        ({"epsilon": 1.0}, "epsilon"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_config_is_rejected(options, message):
    with pytest.raises(ValueError, match=message):
        TrafficWorld(**options)
    with pytest.raises(ValueError, match=message):
        make("traffic", **options)


def test_text_shows_vehicles_as_letters():
    w = world_at({"A": (5, 0), "B": (4, 4)}, render_mode="ansi")
    picture = w.render().splitlines()
    assert picture[0] == "..1##A####2.." and picture[4] == "..##B#3####.."
    assert "A at (5, 0) target 2 visited -" in picture and picture[-1] == "step 0/30"


def test_pettingzoo_parallel_api():
    parallel_test = pytest.importorskip("pettingzoo.test")
    parallel_test.parallel_api_test(TrafficWorld(), num_cycles=100)


# ------------------------------------------------------------------------------------------- baselines


def success_and_collisions(name: str, trials: int) -> tuple[float, float]:
    w = TrafficWorld()
    outcomes = [o for seed in range(trials) for o in play(w, name, seed).values()]
    return outcomes.count("success") / len(outcomes), outcomes.count("collision") / len(outcomes)


@pytest.mark.slow
def test_baselines_bracket_the_game():
    """Random driving rarely succeeds; the collision-avoiding hand policy nearly always does; shortest paths
    blind to other vehicles collide often (so the hand policy's avoidance is what makes it succeed)."""
    random_success, _ = success_and_collisions("random", 200)
    avoiding_success, avoiding_collisions = success_and_collisions("avoiding", 200)
    _, shortest_collisions = success_and_collisions("shortest", 200)
    assert 0.0 < random_success < 0.12
    assert avoiding_success >= 0.9 and avoiding_collisions == 0.0
    assert shortest_collisions >= 0.3


def test_unknown_policy():
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("best", np.random.default_rng(0))


# ----------------------------------------------------------------------------------------------- generated maps


def test_grid_map_puts_cities_clockwise_on_the_outer_ring():
    from world_server.domains.traffic import grid_map

    assert grid_map(3, 3) == "1##2##3\n#..#..#\n#..#..#\n8#####4\n#..#..#\n#..#..#\n7##6##5\n"
    assert grid_map(4, 2).splitlines() == ["1##2##3##4", "#..#..#..#", "#..#..#..#", "8##7##6##5"]
    assert grid_map(6, 6) == grid_map(6, 6)  # deterministic
    for spec, cities, side in (("grid:6x6", 20, 16), ("grid:9x9", 32, 25), ("grid:12x12", 32, 34)):
        w = TrafficWorld(map=spec, vehicles=3)
        assert len(w.map.cities) == cities and w.map.width == w.map.height == side
    big = TrafficWorld(map="grid:12x12", vehicles=3).map
    assert big.cities[10] == (27, 0) and big.rows[0][27] == "a" and big.cities[32] == (6, 33)


def test_vehicle_targets_generalise_the_rotation():
    from world_server.domains.traffic import vehicle_targets

    assert [vehicle_targets(k, 6) for k in range(6)] == [(2, 3), (3, 1), (1, 2), (5, 6), (6, 4), (4, 5)]
    assert [vehicle_targets(k, 8) for k in (6, 7)] == [(8, 1), (1, 2)]  # the incomplete last group: the next two
    for cities in range(3, 33):
        for k in range(cities):
            targets = vehicle_targets(k, cities)
            assert len(set(targets)) == 2 and k + 1 not in targets and all(1 <= t <= cities for t in targets)


def test_thirty_two_vehicles_on_a_generated_grid():
    w = TrafficWorld(map="grid:9x9", vehicles=32)
    obs, infos = w.reset(seed=0)
    assert w.possible_agents[:7] == ["A", "B", "C", "D", "E", "F", "V06"] and w.possible_agents[-1] == "V31"
    assert w.starts["V31"] == w.map.cities[32] and w.targets["V31"] == (1, 2) and w.targets["V29"] == (28, 29)
    assert len(obs) == 32 and all(o.shape == (OBS_DIM,) for o in obs.values())
    assert "V" in w.text().splitlines()[0] and "V31 at (0, 3)" in w.text()


def test_the_avoiding_policy_never_collides_on_a_grid():
    w = TrafficWorld(map="grid:5x5", vehicles=16)
    for seed in range(5):
        outcomes = play(w, "avoiding", seed)
        assert len(outcomes) == 16 and "collision" not in outcomes.values()


def test_map_option_takes_a_grid_or_a_file(tmp_path):
    from launch.config import parse_option

    assert parse_option("traffic", "map=grid:6x6") == ("map", "grid:6x6")
    path = tmp_path / "ten.txt"
    path.write_text("1#2#3#4#5#6#7#8#9#a\n")  # city 10 is 'a'
    w = TrafficWorld(map=str(path), vehicles=10)
    assert w.map.cities[10] == (18, 0) and w.targets["V09"] == (1, 2)
    assert TrafficWorld(map=None).map.rows == TrafficWorld().map.rows  # the default map


@pytest.mark.parametrize(
    "options,message",
    [
        ({"map": "grid:1x5"}, r"W and H in 2\.\.16"),
        ({"map": "grid:6"}, "grid:WxH"),
        ({"map": "nowhere.txt"}, "no file 'nowhere.txt'"),
        ({"map": "grid:3x3", "map_path": "x.txt"}, "not both"),
        ({"map": "grid:3x3", "vehicles": 9}, r"vehicles must be an integer in 1\.\.8 on this map \(8 cities\)"),
        ({"map": "grid:12x12", "vehicles": 33}, r"in 1\.\.32"),
    ],
)
def test_bad_generated_maps(options, message):
    with pytest.raises(ValueError, match=message):
        TrafficWorld(**options)
