"""TrafficWorld: the traffic-control domain of the paper's §4.1.

Map. A text file of equal-length rows: a city is one character of CITY_CHARS ('1'..'9' are cities 1-9, then
'a'..'w' cities 10-32), '#' a single-lane road square, '.' empty. Cells are (x, y), x the column to the east,
y the row to the south. A city counts as road for moving. A map has cities 1..n (n >= 3, each exactly once, none
skipped), all joined by roads. `map="grid:WxH"` generates one (grid_map: a road grid with a city on every
junction of its outer ring, up to 32). The default map (maps/traffic_default.txt):
    ..1#######2..      a ring road (9 x 5) with cities 1, 2, 3 eight squares apart along it;
    ..#.......#..      a cross road (row 2) from city 4 to city 5 that crosses the ring twice;
    4###########5      a side road (column 4) from the cross road through the ring's bottom row
    ..#.#.....#..      down to city 6.
    ..####3####..
    ....#........
    ....6........
Every trip has at least two routes (sharing at most the two-square spurs to cities 4, 5 and 6). The
first-listed-target rule below sends A, B and C clockwise round the ring (A 1 -> 2 -> 3, B 2 -> 3 -> 1,
C 3 -> 1 -> 2); D's trips 4 -> 6 -> 5 cross the ring traffic at the junctions (2, 2), (4, 4) and (10, 2) or
share its roads, and a vehicle that turns the other way meets the ring traffic head-on on a single lane.

Vehicles. Agent ids "A".."F", then "V06".."V31" (`vehicles` 1..32 and at most the map's cities, default 4;
the paper uses 3 and 4). Vehicle k starts at city k; A visits cities 2 and 3, B 3 and 1, C 1 and 2, D 5 and 6,
and by the same rotation E 6 and 4, F 4 and 5, and so on in groups of three cities (vehicle_targets); the two
targets may be visited in either order. The world has no randomness: `reset(seed)` accepts a seed for the API
and every trial starts the same way; variety comes from the agents.

Actions (9): 0 stay; 1..4 move one square N, E, S, W; 5..8 move two squares N, E, S, W (straight on). A move is
masked unless every square it enters is road or city (a speed-2 move needs both). Stay is always valid. A masked
action is played as stay (agents should not send one; the mask is in `infos[agent]["action_mask"]`); an
out-of-range action is a ValueError.

Collisions. During a step every vehicle moves at constant speed along its squares, so a speed-2 vehicle is on
its middle square at half-step, a speed-1 vehicle is between its two squares at half-step and a staying vehicle
is on its own square throughout. Two vehicles collide, and both fail, when
  (a) they end the step on the same road square (not a city), or
  (b) they are on the same road square at half-step: a speed-2 vehicle's middle square is the square of a
      staying vehicle or the middle square of another speed-2 vehicle (driving through a vehicle, or two
      vehicles crossing a junction at once), or
  (c) they cross the same edge between adjacent squares in opposite directions (a head-on pass-through,
      including swapping squares), wherever the edge is, even next to a city: the road is single-lane up to it.
With straight moves these are exactly the cases where two vehicles are at the same point at the same time
t in (0, 1] outside a city square. Several vehicles may collide at once; each fails. Cities hold any number of
vehicles. A vehicle that follows another closely in the same direction does not collide.

Targets. A target is visited when the vehicle ends a step on that city; driving through it at speed 2 does not
count (a vehicle must arrive, as in the paper). The current target is the nearest unvisited target by road
distance (BFS over road squares), ties to the first-listed target (A: 2, B: 3, C: 1, D: 5, E: 6, F: 4, ...).

Ends and rewards (per vehicle). Both targets visited: terminated, reward 1, info success True. Collision:
terminated, reward 0 (a collision in the step that visits the last target is still a collision). Step limit
(`max_steps` steps of the world): truncated, reward 0. Otherwise the reward is 1 / (1 + road distance to the
current target), in (0, 1]. A vehicle that ends leaves the road: it is removed from `agents` and from the
collision checks and sensing of later steps. At its end info also holds "outcome": "success", "collision" or
"timeout".

Observation (25 floats in [0, 1]): the NAM state of `world_server.sensing.nam_state` (21 floats) with the
current target city as T and the other vehicles still on the road as neighbours, then 4 road bits: 1.0 if the
square to the N, E, S, W is road or city. Chebyshev distances.

sigma = 5 (default). In one step two vehicles can meet only if each moves at most two squares, so only when
their road distance, and hence their Chebyshev distance, is at most 4; a neighbour is detectable when
d < sigma, so sigma = 5 is the smallest value under which every vehicle that could collide with this one in the
next step, speed-2 head-on included, is seen. The same sigma applies to the target distance D_t.

max_steps = 40 (default): the shortest tours take 8 steps (A, B, C: 16 squares) and 10 steps (D: 20 squares)
at full speed, and the collision-free hand policy of traffic_policies.py, which waits and detours, needed at
most 21 in 1,000 trials; 40 leaves room for learners. Random driving rarely succeeds: a lone random vehicle
(A) within 40 steps about 5% of the time, a team of four about 1%, most random vehicles colliding; even with
200 steps a random team succeeds only ~7% (`falconet baselines traffic` measures these).

Pure and seeded: no bus, no global state. Follows the PettingZoo Parallel API.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from world_server.domains.base import ParallelWorld
from world_server.sensing import NAM_DIM, nam_state, team_states

Cell = tuple[int, int]
Route = tuple[Cell, ...]
"""The squares a move passes, in order: (start,), (start, end) or (start, middle, end)."""

MAX_VEHICLES = 32
AGENT_IDS = ("A", "B", "C", "D", "E", "F") + tuple(f"V{k:02d}" for k in range(6, MAX_VEHICLES))
"""The vehicle ids in order: A..F, then V06..V31 (the number is the vehicle's index from 0); a team of N has the
first N."""
HEADINGS: tuple[Cell, ...] = ((0, -1), (1, 0), (0, 1), (-1, 0))  # N, E, S, W
ACTIONS: tuple[tuple[int, int, int], ...] = ((0, 0, 0),) + tuple(
    (dx, dy, speed) for speed in (1, 2) for dx, dy in HEADINGS
)
"""(dx, dy, speed) of actions 0..8: stay, N1, E1, S1, W1, N2, E2, S2, W2."""
VEHICLE_MARKS = "ABCDEFV"  # a vehicle's character in text(): its id's first letter
OBS_DIM = NAM_DIM + 4
DEFAULT_MAP = Path(__file__).with_name("maps") / "traffic_default.txt"
CITY_CHARS = "123456789abcdefghijklmnopqrstuvw"
"""The map characters of cities 1..32, in order: '1'..'9', then 'a' (city 10) .. 'w' (city 32)."""
MAX_CITIES = len(CITY_CHARS)
MIN_CITIES = 3
GRID_SPACING = 3  # squares from one junction of a generated grid to the next


def vehicle_targets(k: int, cities: int) -> tuple[int, int]:
    """The two target cities of vehicle k (from 0; it starts at city k + 1) on a map of `cities` cities.

    The cities go in groups of three (1-3, 4-6, ...) and a vehicle visits the other two cities of its group,
    the next one round the group first (A: 2 and 3, B: 3 and 1, C: 1 and 2, D: 5 and 6, ...). A vehicle whose
    group is incomplete (the last one or two cities when `cities` is not a multiple of three) visits the next
    two cities after its own, counting on from the last city to city 1."""
    base = 3 * (k // 3)
    if base + 3 <= cities:
        return base + (k + 1) % 3 + 1, base + (k + 2) % 3 + 1
    return (k + 1) % cities + 1, (k + 2) % cities + 1


def grid_map(columns: int, rows: int) -> str:
    """The text of a generated map: a road grid of `columns` x `rows` junctions, GRID_SPACING squares apart,
    with a city on each junction of its outer ring, numbered clockwise from the north-west corner, at most
    MAX_CITIES (the first ones clockwise). Deterministic from its parameters; `map=grid:WxH` (docs/worlds.md)."""
    if not 2 <= columns <= 16 or not 2 <= rows <= 16:
        raise ValueError(f"map grid:WxH takes W and H in 2..16, got grid:{columns}x{rows}")
    width, height = GRID_SPACING * (columns - 1) + 1, GRID_SPACING * (rows - 1) + 1
    cells = [
        ["#" if x % GRID_SPACING == 0 or y % GRID_SPACING == 0 else "." for x in range(width)] for y in range(height)
    ]
    ring = [(i, 0) for i in range(columns)] + [(columns - 1, j) for j in range(1, rows)]  # clockwise
    ring += [(i, rows - 1) for i in reversed(range(columns - 1))] + [(0, j) for j in reversed(range(1, rows - 1))]
    for number, (i, j) in enumerate(ring[:MAX_CITIES]):
        cells[GRID_SPACING * j][GRID_SPACING * i] = CITY_CHARS[number]
    return "\n".join("".join(row) for row in cells) + "\n"


def load_map(spec: str | None) -> RoadMap:
    """The RoadMap of a `map` option: None the default map, "grid:WxH" a generated grid (grid_map), else the
    path of a map file."""
    if spec is None:
        return RoadMap.from_file(DEFAULT_MAP)
    if spec.startswith("grid:"):
        size = spec[len("grid:") :].lower().split("x")
        if len(size) != 2 or not all(part.isdigit() for part in size):
            raise ValueError(f"map must be grid:WxH (e.g. grid:6x6) or a map file, got {spec!r}")
        return RoadMap(grid_map(int(size[0]), int(size[1])), spec)
    if not Path(spec).is_file():
        raise ValueError(f"map must be grid:WxH (e.g. grid:6x6) or a map file; no file {spec!r}")
    return RoadMap.from_file(spec)


class RoadMap:
    """A parsed traffic map with its move tables and road distances, all computed once.

    Attributes:
        rows: the map text, one string per row.
        width, height: size in squares.
        cities: city number (1..n) -> its cell. city_at: the inverse.
        routes: road cell -> per action the Route of the move, or None where it is masked.
        masks: road cell -> read-only int8 action mask (1 = valid), shape (9,).
        road_bits: read-only float64 array, per road cell a row (N, E, S, W), 1.0 where the neighbour square is
            road or city. road_row: road cell -> its row of road_bits.
        dist: city -> {road cell: road distance in squares to that city}.
    """

    def __init__(self, text: str, source: str = "<text>") -> None:
        lines = [line.rstrip() for line in text.splitlines()]
        while lines and not lines[-1]:
            lines.pop()
        while lines and not lines[0]:
            lines.pop(0)
        if not lines:
            raise ValueError(f"traffic map {source} is empty")
        if len({len(line) for line in lines}) != 1:
            raise ValueError(
                f"traffic map {source}: rows must all have the same length, got {sorted({len(line) for line in lines})}"
            )
        self.rows = tuple(lines)
        self.width, self.height = len(lines[0]), len(lines)
        self.cities: dict[int, Cell] = {}
        road: set[Cell] = set()
        for y, line in enumerate(lines):
            for x, ch in enumerate(line):
                if ch in CITY_CHARS:
                    number = CITY_CHARS.index(ch) + 1
                    if number in self.cities:
                        raise ValueError(
                            f"traffic map {source}: city {ch} appears twice, at {self.cities[number]} and {(x, y)}"
                        )
                    self.cities[number] = (x, y)
                elif ch not in "#.":
                    raise ValueError(
                        f"traffic map {source}: unknown character {ch!r} at (x={x}, y={y}); use '1'..'9' and then "
                        f"'a'..'w' for cities 1..{MAX_CITIES}, '#' for road, '.' for empty"
                    )
                if ch != ".":
                    road.add((x, y))
        missing = [CITY_CHARS[c - 1] for c in range(1, max(self.cities, default=0) + 1) if c not in self.cities]
        if missing:
            raise ValueError(f"traffic map {source}: missing city {', '.join(missing)}")
        if len(self.cities) < MIN_CITIES:
            raise ValueError(f"traffic map {source}: needs at least {MIN_CITIES} cities, got {len(self.cities)}")
        self.city_at: dict[Cell, int] = {cell: c for c, cell in self.cities.items()}
        self.dist = {c: road_distances(cell, road) for c, cell in self.cities.items()}
        cut_off = [CITY_CHARS[c - 1] for c in sorted(self.cities) if self.cities[c] not in self.dist[1]]
        if cut_off:
            raise ValueError(f"traffic map {source}: no road from city 1 to city {', '.join(cut_off)}")
        self.routes: dict[Cell, tuple[Route | None, ...]] = {}
        self.masks: dict[Cell, np.ndarray] = {}
        self.road_row: dict[Cell, int] = {}
        for x, y in sorted(road):
            routes = tuple(_route((x, y), dx, dy, speed, road) for dx, dy, speed in ACTIONS)
            mask = np.array([r is not None for r in routes], np.int8)
            mask.flags.writeable = False
            self.routes[(x, y)], self.masks[(x, y)] = routes, mask
            self.road_row[(x, y)] = len(self.road_row)
        self.road_bits = np.array([[float((x + dx, y + dy) in road) for dx, dy in HEADINGS] for x, y in self.road_row])
        self.road_bits.flags.writeable = False

    @classmethod
    def from_file(cls, path: str | Path) -> RoadMap:
        return cls(Path(path).read_text(), str(path))

    def is_road(self, cell: Cell) -> bool:
        """True for road and city squares."""
        return cell in self.routes


def road_distances(start: Cell, road: set[Cell] | dict[Cell, Any]) -> dict[Cell, int]:
    """Road distance in squares (BFS) from `start` to every cell of `road` connected to it."""
    dist = {start: 0}
    queue = deque([start])
    while queue:
        x, y = queue.popleft()
        for dx, dy in HEADINGS:
            n = (x + dx, y + dy)
            if n in road and n not in dist:
                dist[n] = dist[(x, y)] + 1
                queue.append(n)
    return dist


def _route(cell: Cell, dx: int, dy: int, speed: int, road: set[Cell]) -> Route | None:
    """The squares a move passes, or None if one it enters is not road."""
    squares = [(cell[0] + k * dx, cell[1] + k * dy) for k in range(speed + 1)]
    return tuple(squares) if all(s in road for s in squares[1:]) else None


def collisions(routes: dict[str, Route], cities: dict[Cell, int] | set[Cell]) -> set[str]:
    """The agents that collide when every agent drives its Route in the same step (rules (a)-(c) above)."""
    hit: set[str] = set()
    ends: dict[Cell, str] = {}
    halves: dict[Cell, str] = {}
    edges: dict[tuple[Cell, Cell], list[str]] = {}
    for agent, route in routes.items():
        half = route[1] if len(route) == 3 else (route[0] if len(route) == 1 else None)
        for cell, seen in ((route[-1], ends), (half, halves)):
            if cell is not None and cell not in cities:
                other = seen.setdefault(cell, agent)
                if other != agent:
                    hit.update((agent, other))
        for edge in zip(route, route[1:]):
            edges.setdefault(edge, []).append(agent)
    for (u, v), agents in edges.items():
        if (v, u) in edges:
            hit.update(agents)
    return hit


class TrafficWorld(ParallelWorld):
    """Traffic control with the PettingZoo Parallel API (agents "A".., AGENT_IDS; rules in the module docstring).

    Args:
        map_path: a map file; None for the default map (or `map`).
        map: "grid:WxH" for a generated grid (grid_map) or the path of a map file; None for the default map.
        vehicles: team size, 1..32 and at most the map's cities (AGENT_IDS in order).
        max_steps: step limit of a trial, >= 1.
        sigma: NAM critical-point distance in squares, > 0.
        epsilon: NAM dummy value, in [0, 1).
        render_mode: None or "ansi".

    State you may set by hand after reset (tests do): `pos[agent]` (a road cell), `visited[agent]` (a set of
    target cities), `agents` (the vehicles on the road) and `steps`.
    """

    metadata = {"name": "traffic_v0", "render_modes": ["ansi"], "is_parallelizable": True}
    default_action = 0  # stay: what the world server plays for an agent whose action is missing

    def __init__(
        self,
        map_path: str | None = None,
        vehicles: int = 4,
        map: str | None = None,
        max_steps: int = 40,
        sigma: float = 5.0,
        epsilon: float = 0.001,
        render_mode: str | None = None,
    ) -> None:
        if map is not None and map_path is not None:
            raise ValueError("give the traffic map as map or as map_path, not both")
        road_map = load_map(map if map_path is None else map_path)
        most = min(MAX_VEHICLES, len(road_map.cities))
        if isinstance(vehicles, bool) or not isinstance(vehicles, int) or not 1 <= vehicles <= most:
            raise ValueError(
                f"vehicles must be an integer in 1..{most} on this map ({len(road_map.cities)} cities), got {vehicles!r}"
            )
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        if not sigma > 0:
            raise ValueError(f"sigma must be > 0, got {sigma!r}")
        if not 0 <= epsilon < 1:
            raise ValueError(f"epsilon must be in [0, 1), got {epsilon!r}")
        super().__init__(spaces.Box(0.0, 1.0, (OBS_DIM,), np.float64), spaces.Discrete(len(ACTIONS)), render_mode)
        self.map = road_map
        self.vehicles, self.max_steps = vehicles, max_steps
        self.sigma, self.epsilon = float(sigma), float(epsilon)
        self.possible_agents = list(AGENT_IDS[:vehicles])
        self.starts: dict[str, Cell] = {a: self.map.cities[k + 1] for k, a in enumerate(self.possible_agents)}
        self.targets = {a: vehicle_targets(k, len(self.map.cities)) for k, a in enumerate(self.possible_agents)}
        self.pos: dict[str, Cell] = dict(self.starts)
        self.visited: dict[str, set[int]] = {a: set() for a in self.possible_agents}
        self.steps = 0

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Every vehicle at its start city, nothing visited. The seed is accepted and unused (no randomness)."""
        self.agents = list(self.possible_agents)
        self.pos = dict(self.starts)
        self.visited = {a: set() for a in self.possible_agents}
        self.steps = 0
        return (
            self.observations(self.agents),
            {a: {"action_mask": self.map.masks[self.pos[a]]} for a in self.agents},
        )

    def current_target(self, agent: str) -> int:
        """The nearest unvisited target city of `agent` by road distance (ties: the first-listed target)."""
        (first, second), visited = self.targets[agent], self.visited[agent]
        if first in visited or second in visited:
            return second if first in visited else first
        dist, here = self.map.dist, self.pos[agent]
        return first if dist[first][here] <= dist[second][here] else second

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        """Move every vehicle on the road at once, then judge collisions, visits, success and the step limit."""
        if not self.agents:
            raise RuntimeError("step() called on a finished trial; call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for {', '.join(missing)}")
        pos, road = self.pos, self.map
        routes = {}
        for agent in self.agents:
            action = int(actions[agent])
            if not 0 <= action < len(ACTIONS):
                raise ValueError(f"action {action} of {agent} out of range [0, {len(ACTIONS)})")
            routes[agent] = road.routes[pos[agent]][action] or (pos[agent],)
        crashed = collisions(routes, road.city_at)
        self.steps += 1
        timeout = self.steps >= self.max_steps
        rewards, terms, truncs, infos, ended = {}, {}, {}, {}, []
        for agent, route in routes.items():
            here = pos[agent] = route[-1]
            city = road.city_at.get(here)
            visited = self.visited[agent]
            if city in self.targets[agent] and agent not in crashed:
                visited.add(city)
            success = len(visited) == 2 and agent not in crashed
            terms[agent] = success or agent in crashed
            truncs[agent] = timeout and not terms[agent]
            info: dict[str, Any] = {"action_mask": road.masks[here]}
            if terms[agent] or truncs[agent]:
                rewards[agent] = 1.0 if success else 0.0
                info["success"] = success
                info["outcome"] = "success" if success else ("collision" if agent in crashed else "timeout")
                ended.append(agent)
            else:
                rewards[agent] = 1.0 / (1.0 + road.dist[self.current_target(agent)][here])
            infos[agent] = info
        self.agents = [a for a in self.agents if a not in ended]
        return self.observations(list(routes)), rewards, terms, truncs, infos

    def observations(self, agents: list[str]) -> dict[str, np.ndarray]:
        """The sensory states of `agents` (observe's): of those on the road from one kernel call, of those that
        have just left it one by one."""
        on_road = self.agents
        pos, cities, road_row = self.pos, self.map.cities, self.map.road_row
        team = tuple(pos[a] for a in on_road)
        targets = tuple(cities[self.current_target(a)] if len(self.visited[a]) < 2 else pos[a] for a in on_road)
        rows = tuple(road_row[cell] for cell in team)
        states = team_states(team, targets, self.sigma, self.epsilon, extra=self.map.road_bits, rows=rows)
        by_agent = dict(zip(on_road, states))
        return {a: by_agent[a] if a in by_agent else self.observe(a) for a in agents}

    def observe(self, agent: str) -> np.ndarray:
        """The 25-float sensory state of `agent` (layout in the module docstring)."""
        pos = self.pos
        here = pos[agent]
        team = [here] + [pos[a] for a in self.agents if a != agent]
        target = self.map.cities[self.current_target(agent)] if len(self.visited[agent]) < 2 else here
        return nam_state(0, team, target, self.sigma, self.epsilon, self.map.road_bits[self.map.road_row[here]])

    def text(self) -> str:
        """The map with each vehicle on the road as its id's first letter (A..F, V beyond; '*' for several in one
        city), then one line
        per vehicle on the road (cell, current target, visited targets) and the step count."""
        rows = [list(row) for row in self.map.rows]
        lines = []
        for agent in self.agents:
            x, y = self.pos[agent]
            rows[y][x] = "*" if rows[y][x] in VEHICLE_MARKS else agent[0]
            visited = ",".join(map(str, sorted(self.visited[agent]))) or "-"
            lines.append(f"{agent} at {(x, y)} target {self.current_target(agent)} visited {visited}")
        picture = ["".join(r) for r in rows]
        return "\n".join(picture + lines + [f"step {self.steps}/{self.max_steps}"])
