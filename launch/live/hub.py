"""LiveHub: what a live view knows of a run, written by the run's thread and read by the web server's.

Every write is O(1) under one lock and never waits for a reader: trial rows are appended (a reader keeps its
own cursor into them), and the board and the process health are single slots that a newer value replaces, so a
page that reads slowly or not at all only misses boards, never holds up the run.
"""

from __future__ import annotations

import collections
import ipaddress
import threading
import time
from dataclasses import dataclass
from typing import Any

from launch.results import WINDOW
from world_server.domains.herding import SHEPHERD_MARKS
from world_server.domains.traffic import CITY_CHARS, VEHICLE_MARKS

# How the page draws a domain's text picture (env.text()): character -> (CSS class, "cell" or "piece", label).
# Characters not listed are background.
LEGENDS: dict[str, dict[str, tuple[str, str, str]]] = {
    "herding": {
        "=": ("corral", "cell", "corral"),
        "o": ("sheep", "piece", "sheep"),
        **{c: ("shepherd", "piece", "shepherd") for c in SHEPHERD_MARKS},
    },
    "traffic": {
        "#": ("road", "cell", "road"),
        **{c: ("city", "cell", "city") for c in CITY_CHARS},
        **{c: ("vehicle", "piece", "vehicle") for c in VEHICLE_MARKS},
        "*": ("vehicle", "piece", "vehicles in a city"),
    },
    "minefield": {
        "*": ("mine", "cell", "mine"),
        "T": ("target", "cell", "target"),
        **{c: ("vehicle", "piece", "vehicle") for c in "^/>\\v<"},
    },
}


@dataclass
class Cursor:
    """How far one reader (one open page) has read the hub."""

    rows: int = 0
    board: int = 0
    health: int = 0
    config: int = 0


class LiveHub:
    """The live state of one run: its configuration, trial rows, the latest board and the process health.

    Args:
        config: the run's configuration as shown on the page (JSON-serialisable).
        domain: the domain's name (how the board is drawn: LEGENDS).
        total: trials per seed (None: not known, e.g. a watched run).
        board_fps: frames per second the page animates a board at; a new board is wanted only once the page
            has had the time to show the last one.
    """

    def __init__(self, config: dict[str, Any], domain: str, total: int | None, board_fps: float = 4.0) -> None:
        if not board_fps > 0:
            raise ValueError(f"board_fps must be > 0, got {board_fps}")
        self._lock = threading.Lock()
        self._config, self.domain, self.total, self.board_fps = dict(config), domain, total, float(board_fps)
        self._config_version = 1
        self._rows: list[list[float]] = []  # [seed, trial, success, moving success, nodes]
        self._recent: collections.deque[float] = collections.deque(maxlen=WINDOW)
        self._seed: int | None = None
        self._board: dict[str, Any] | None = None
        self._board_version = 0
        self._board_due = 0.0  # monotonic time after which a new board is wanted
        self._health: dict[str, dict[str, Any]] = {}
        self._health_version = 0
        self.readers = 0  # open pages (the server counts them)

    # ------------------------------------------------------------------ written by the run

    def trial(self, seed: int, trial: int, success: float, nodes: int) -> None:
        """One finished trial; the moving success is over the seed's last WINDOW trials."""
        with self._lock:
            if seed != self._seed:
                self._seed = seed
                self._recent.clear()
            self._recent.append(float(success))
            moving = sum(self._recent) / len(self._recent)
            self._rows.append([seed, trial, float(success), moving, int(nodes)])

    def wants_board(self) -> bool:
        """Whether a page is open and has shown the last board: then the run records the next trial's frames."""
        return self.readers > 0 and time.monotonic() >= self._board_due

    def board(self, seed: int, trial: int, frames: list[str], outcome: str) -> None:
        """The text pictures (env.text()) of one trial, before its first step and after each step."""
        if not frames:
            return
        with self._lock:
            self._board = {"seed": seed, "trial": trial, "frames": list(frames), "outcome": outcome}
            self._board_version += 1
            self._board_due = time.monotonic() + len(frames) / self.board_fps

    def health(self, processes: dict[str, dict[str, Any]]) -> None:
        """Process name -> {"alive": bool, "restarts": int, "invalid": int or None, ...}; replaces the last."""
        with self._lock:
            if processes != self._health:
                self._health = {name: dict(p) for name, p in processes.items()}
                self._health_version += 1

    def update_config(self, **entries: Any) -> None:
        """Add or replace entries of the configuration shown (e.g. what a watcher learns from the bus)."""
        with self._lock:
            if any(self._config.get(k) != v for k, v in entries.items()):
                self._config.update(entries)
                self._config_version += 1

    # ------------------------------------------------------------------ read by the server

    def news(self, cursor: Cursor) -> dict[str, Any] | None:
        """What `cursor`'s reader has not seen yet (None: nothing), advancing the cursor."""
        out: dict[str, Any] = {}
        with self._lock:
            if cursor.config != self._config_version:
                cursor.config = self._config_version
                out["config"] = dict(self._config)
                out["domain"], out["total"] = self.domain, self.total
                out["legend"] = {c: list(v) for c, v in LEGENDS.get(self.domain, {}).items()}
            if cursor.rows < len(self._rows):
                out["rows"] = self._rows[cursor.rows :]
                cursor.rows = len(self._rows)
            if cursor.board != self._board_version and self._board is not None:
                cursor.board = self._board_version
                out["board"] = self._board
            if cursor.health != self._health_version:
                cursor.health = self._health_version
                out["health"] = self._health
        if out:
            out["fps"] = self.board_fps
        return out or None


def parse_address(text: str) -> tuple[str, int]:
    """`[HOST:]PORT` of --live: (host, port); the host defaults to 127.0.0.1 and port 0 means a free port."""
    host, sep, port_text = str(text).rpartition(":")
    host = host.strip("[]") if sep else "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"--live takes [HOST:]PORT (e.g. 8050 or 0.0.0.0:8050), got {text!r}") from None
    if not 0 <= port <= 65535 or not host:
        raise ValueError(f"--live takes [HOST:]PORT with a port in 0..65535, got {text!r}")
    return host, port


def is_loopback(host: str) -> bool:
    """Whether `host` names only this machine (127.0.0.0/8, ::1 or localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
