"""The live view (launch/live): the hub and server on their own, the board replay, `falconet watch` on a
distributed run, and the page in a real browser (headless Chromium through Playwright; skipped, with the
reason, where either is missing).

Runs are real: `falconet run` subprocesses and a real router; the tests wait on the page's contents and on
messages, with timeouts, never on sleeps.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from launch.config import RunConfig
from launch.distributed import DistributedOptions, run_distributed
from launch.inprocess import run_inprocess
from launch.live.browser import CHROMIUM, headless_context
from launch.live.bus import replay_frames
from launch.live.hub import Cursor, LiveHub, parse_address
from launch.live.server import LiveServer
from launch.router import local_router
from world_server.domains import make, trial_seed

pytestmark = pytest.mark.timeout(240)

PY = sys.executable
# what the page's board canvas drew last: {kind: count} (its data-drawn attribute)
DRAWN = "JSON.parse(document.getElementById('board').dataset.drawn)"
# how many pixels of the board canvas have the colour [r, g, b]
COLORED = """([r, g, b]) => {
  const canvas = document.getElementById('board');
  const data = canvas.getContext('2d').getImageData(0, 0, canvas.width, canvas.height).data;
  let n = 0;
  for (let i = 0; i < data.length; i += 4) if (data[i] === r && data[i + 1] === g && data[i + 2] === b) n++;
  return n;
}"""


# ---------------------------------------------------------------------------------------------- parts


def test_parse_address():
    assert parse_address("0") == ("127.0.0.1", 0)
    assert parse_address("8050") == ("127.0.0.1", 8050)
    assert parse_address("0.0.0.0:8050") == ("0.0.0.0", 8050)
    assert parse_address("[::1]:9000") == ("::1", 9000)
    for bad in ("x", "70000", "host:"):
        with pytest.raises(ValueError, match="--live"):
            parse_address(bad)


def test_hub_hands_each_reader_what_it_has_not_seen():
    hub = LiveHub({"domain": "herding"}, "herding", 10, board_fps=1000.0)
    first, late = Cursor(), Cursor()
    news = hub.news(first)
    assert news is not None and news["config"] == {"domain": "herding"} and "=" in news["legend"]
    assert hub.news(first) is None
    assert not hub.wants_board()  # no page open: no frames are recorded
    hub.readers = 1
    assert hub.wants_board()
    for trial in (1, 2, 3):
        hub.trial(0, trial, float(trial % 2), 10 * trial)
    hub.board(0, 2, ["a"], "failure")
    hub.board(0, 3, ["b", "c"], "success")  # replaces the board not yet read
    news = news_of(hub, first)
    assert [r[1] for r in news["rows"]] == [1, 2, 3] and news["rows"][2][3] == pytest.approx(2 / 3)
    assert news["board"]["trial"] == 3 and "config" not in news
    hub.trial(1, 1, 1.0, 5)  # a new seed: its own moving success
    assert news_of(hub, first)["rows"] == [[1, 1, 1.0, 1.0, 5]]
    assert len(news_of(hub, late)["rows"]) == 4


def news_of(hub: LiveHub, cursor: Cursor) -> dict:
    """The hub's news for `cursor`, which must have some."""
    news = hub.news(cursor)
    assert news is not None
    return news


def test_server_needs_the_token_when_secure():
    hub = LiveHub({"x": 1}, "echo", 3)
    with LiveServer(hub, "127.0.0.1", 0, secure=True) as server:
        base = f"http://127.0.0.1:{server.port}/"
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(base, timeout=10)
        assert err.value.code == 403
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(base + "state?token=wrong", timeout=10)
        assert b"falconet live" in urllib.request.urlopen(server.url, timeout=10).read()
        state = json.loads(urllib.request.urlopen(f"{base}state?token={server.token}", timeout=10).read())
        assert state["config"] == {"x": 1} and state["total"] == 3
    with LiveServer(LiveHub({}, "echo", 1)) as plain:
        assert plain.token is None and plain.url == f"http://127.0.0.1:{plain.port}/"


def test_server_refuses_a_port_in_use():
    with LiveServer(LiveHub({}, "echo", 1)) as server:
        with pytest.raises(ValueError, match="cannot listen"):
            LiveServer(LiveHub({}, "echo", 1), "127.0.0.1", server.port)


@pytest.mark.parametrize("domain", ["herding", "traffic", "minefield"])
def test_replayed_board_is_the_played_one(domain):
    """A trial played again from its world seed and its actions gives the very pictures of the trial."""
    env, rng, seed, trial = make(domain), np.random.default_rng(3), 5, 7
    obs, infos = env.reset(seed=trial_seed(seed, trial))
    frames, actions, step = [env.text()], {}, 0
    while env.agents:
        masks = {a: infos[a]["action_mask"] for a in env.agents}
        chosen = {a: int(rng.choice(np.flatnonzero(m))) for a, m in masks.items()}
        actions[step] = chosen
        obs, _, _, _, infos = env.step(chosen)
        frames.append(env.text())
        step += 1
    assert replay_frames(domain, {}, seed, trial, actions) == frames


# ---------------------------------------------------------------------------------------------- helpers


class Live:
    """A `falconet` subprocess that serves a live view; its URL from the line it prints on stderr."""

    def __init__(self, args: list[str]) -> None:
        self.proc = subprocess.Popen([PY, "-m", "launch", *args], stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        stderr = self.proc.stderr
        assert stderr is not None
        self.url = ""
        for line in stderr:
            self.lines.append(line)
            found = re.search(r"live view (?:of run \S+ )?at (\S+)", line)
            if found:
                self.url = found.group(1)
                break
        assert self.url, "".join(self.lines)
        # keep reading, so that a full pipe never blocks the run
        self._drain = threading.Thread(target=lambda: self.lines.extend(stderr), daemon=True)
        self._drain.start()

    def state(self) -> dict:
        return json.loads(urllib.request.urlopen(self.url + "state", timeout=10).read())

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(60)


class EventReader:
    """An open page as far as the server knows: reads /events until closed."""

    def __init__(self, url: str) -> None:
        self.stream = urllib.request.urlopen(url + "events", timeout=120)
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        try:
            while self.stream.readline():
                pass
        except (OSError, ValueError, AttributeError):  # closed by close() under the reading thread
            pass

    def close(self) -> None:
        self.stream.close()


@pytest.fixture
def browser(tmp_path) -> Iterator:
    """A headless Chromium page (Playwright driving Debian's chromium)."""
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install playwright)")
    with sync_playwright() as p:
        context = headless_context(p, str(tmp_path / "chromium-profile"), viewport={"width": 1300, "height": 850})
        try:
            page = context.new_page()
            page.set_default_timeout(120_000)  # a loaded machine: the run's first trials can take a while
            yield page
        finally:
            context.close()


# ---------------------------------------------------------------------------------------------- in a browser


@pytest.mark.slow
def test_page_of_an_inprocess_herding_run(browser, tmp_path):
    """The trial counter advances, the success curve gains points, the board shows three shepherds and a sheep."""
    live = Live(["run", "herding", "--mode", "inprocess", "--trials", "100000", "--out", str(tmp_path), "--live", "0"])
    try:
        page = browser
        page.goto(live.url)
        page.wait_for_function("/trial \\d+ of 100000/.test(document.getElementById('trial').textContent)")
        found = re.search(r"trial (\d+)", page.inner_text("#trial"))
        assert found is not None
        trial = int(found.group(1))
        points = int(page.get_attribute("#success-curve", "data-points"))
        page.wait_for_function(
            f"parseInt(/trial (\\d+)/.exec(document.getElementById('trial').textContent)[1]) > {trial}"
        )
        page.wait_for_function(
            f"parseInt(document.getElementById('success-curve').getAttribute('data-points')) > {points}"
        )
        page.wait_for_function(f"{DRAWN}.shepherd === 3 && {DRAWN}.sheep === 1")
        assert page.evaluate(DRAWN)["corral"] > 0
        assert page.evaluate(COLORED, [0x1F, 0x77, 0xB4]) > 0  # the shepherds' blue is on the canvas
        assert re.fullmatch(r"step \d+/60", page.get_attribute("#board", "data-caption"))
        assert "herding" in page.inner_text("#domain") and '"nam"' in page.inner_text("#config")
        assert "runner (in-process)" in page.inner_text("#health")
    finally:
        live.stop()


@pytest.mark.slow
def test_health_panel_lists_every_process_of_a_distributed_run(browser, tmp_path):
    live = Live(["run", "herding", "--trials", "2000", "--out", str(tmp_path), "--run", "livehealth", "--live", "0"])
    try:
        page = browser
        page.goto(live.url)
        names = ["store", "world", "agent shepherd-0", "agent shepherd-1", "agent shepherd-2"]
        condition = " && ".join(
            f"(document.querySelector('#health tr[data-process=\"{n}\"] td.alive') !== null)" for n in names
        )
        page.wait_for_function(condition)
        page.wait_for_function(f"{DRAWN}.shepherd === 3")
        page.screenshot(path=str(tmp_path / "live.png"), full_page=True)
        rows = page.locator("#health tbody tr").all_inner_texts()
        assert len(rows) == len(names) and all("alive\t0" in r for r in rows), rows
    finally:
        live.stop()
    assert live.proc.returncode in (0, 1, 130), "".join(live.lines)


# ---------------------------------------------------------------------------------------------- watch


@pytest.mark.slow
def test_watch_changes_nothing_of_the_run(tmp_path):
    """`falconet watch` on a distributed minefield run (with a page open, so it samples boards): the run's trials
    are those of the in-process run of the same seed (the distributed tests' determinism, when no action was
    missing), the watcher saw every row, and the board it drew is exactly the recorded in-process trial."""
    trials = 120
    router = local_router()
    watch = None
    try:
        watch = Live(
            ["watch", "--connect", router.endpoint, "--run", "watched", "--live", "0", "--domain", "minefield"]
        )
        page = EventReader(watch.url)
        config = RunConfig("minefield", trials=trials, mode="distributed", out=str(tmp_path / "d"))
        options = DistributedOptions(connect=[router.endpoint], run="watched", max_lag=0)  # deterministic
        (dist,), (summary,) = run_distributed(config, options)
        state = watch.state()
        page.close()
    finally:
        if watch is not None:
            watch.stop()
        router.close()
    assert [r[1] for r in state["rows"]] == list(range(1, trials + 1))
    assert set(state["health"]) == {"store", "world", "agent vehicle"}
    board = state["board"]  # a page was open: the watcher sampled trials
    assert board["seed"] == 0 and 1 <= board["trial"] <= trials and board["frames"][0].endswith("step 0/30")
    (local,) = run_inprocess(RunConfig("minefield", trials=trials, record=1, out=str(tmp_path / "local")))
    if summary["missing"] == 0:
        strip = lambda res: [(r.trial, r.success, r.steps, r.nodes, round(r.epsilon, 12)) for r in res.rows]  # noqa
        assert strip(dist) == strip(local)
        recorded = json.loads((tmp_path / "local" / "replays" / f"seed0_trial{board['trial']}.json").read_text())
        assert board["frames"] == recorded["frames"] and board["outcome"] == recorded["outcome"]


def test_live_page_url_and_bad_address(tmp_path):
    proc = subprocess.run(
        [
            PY,
            "-m",
            "launch",
            "run",
            "echo",
            "--mode",
            "inprocess",
            "--trials",
            "2",
            "--out",
            str(tmp_path),
            "--live",
            "x",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "--live takes [HOST:]PORT" in proc.stderr
    assert not Path(tmp_path / "trials.csv").exists()
