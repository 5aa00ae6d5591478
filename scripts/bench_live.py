"""Does the live view slow a run? Env steps/s of `falconet run ... --live 0` with the page open, against the
same run without --live, in A/B pairs (docs/live.md, "Cost").

Each run is its own `falconet run` process; the pairs alternate which goes first, so a drift of the machine's
speed hits both sides alike. The page is a headless Chromium (Playwright driving /usr/bin/chromium, started once
before the first run, so that both sides of a pair run beside the same browser and only the open page differs)
or, with `--page events`, a plain reader of the event stream. Prints, per pair, each run's env_steps_per_s (from
summary.json), the CPU seconds of the run's own process and of the browser while the page was open, and the
load average; then the median ratios live / plain with a 95% interval of the median (from the order
statistics of the pairs' ratios).

    python scripts/bench_live.py --pairs 12 -- herding --trials 300 --mode inprocess

With `--page-cost SECONDS` it runs nothing and measures the browser alone: its CPU seconds per second showing
a page fed by a hub in this process (200 trials a second, a new board whenever the page wants one).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import urllib.request
from pathlib import Path

from launch.live.browser import headless_context

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def run_once(run_args: list[str], live: bool, viewer: Viewer, out: Path) -> tuple[float, float, float]:
    """One run: its env_steps_per_s, the CPU seconds (user + system) of its process, and the browser's CPU
    seconds while the page was open (0 without --live)."""
    cmd = [sys.executable, "-m", "launch", "run", *run_args, "--out", str(out), *(["--live", "0"] if live else [])]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    lines: list[str] = []
    browser_cpu = 0.0
    if live:
        for line in proc.stderr:
            lines.append(line)
            found = re.search(r"live view at (\S+)", line)
            if found:
                browser_cpu = -viewer.open(found.group(1))
                break
    lines.extend(proc.stderr)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if live:
        browser_cpu += viewer.close()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{''.join(lines[-20:])}")
    rate = float(json.loads((out / "summary.json").read_text())["env_steps_per_s"])
    return rate, usage.ru_utime + usage.ru_stime, browser_cpu


def browser_cpu_s() -> float:
    """CPU seconds (user + system) so far of this process's descendants that are Chromium's processes."""
    parents: dict[int, int] = {}
    cpu: dict[int, float] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            command = Path(f"/proc/{entry}/cmdline").read_bytes()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        parents[int(entry)] = int(fields[1])
        if b"chromium" in command.split(b"\0")[0]:
            cpu[int(entry)] = (int(fields[11]) + int(fields[12])) / CLOCK_TICKS

    def ours(pid: int) -> bool:
        while pid > 1:
            if pid == os.getpid():
                return True
            pid = parents.get(pid, 1)
        return False

    return sum(seconds for pid, seconds in cpu.items() if ours(pid))


class Viewer:
    """What has the page open, in a thread of its own: a headless Chromium started once, before the first run,
    or a plain reader of the event stream. `open` and `close` return the browser's CPU seconds so far."""

    def __init__(self, page: str) -> None:
        self.page = page
        self._urls: queue.Queue[str | None] = queue.Queue()
        self._opened, self._closed, self._started = threading.Event(), threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._browse if page == "browser" else self._read, daemon=True)
        self._thread.start()
        if not self._started.wait(120):
            raise SystemExit(f"the {page} viewer did not start")

    def open(self, url: str) -> float:
        self._opened.clear()
        self._closed.clear()
        self._urls.put(url)
        self._opened.wait(60)
        return browser_cpu_s()

    def close(self) -> float:
        used = browser_cpu_s()
        self._closed.set()
        return used

    def stop(self) -> None:
        self._closed.set()
        self._urls.put(None)
        self._thread.join(30)

    def _browse(self) -> None:
        from playwright.sync_api import sync_playwright

        with tempfile.TemporaryDirectory() as profile, sync_playwright() as p:
            context = headless_context(p, profile)
            self._started.set()
            while (url := self._urls.get()) is not None:
                tab = context.new_page()
                tab.goto(url, wait_until="commit")
                self._opened.set()
                self._closed.wait()  # the page runs on its own; nothing here polls it
                tab.close()
            context.close()

    def _read(self) -> None:
        self._started.set()
        while (url := self._urls.get()) is not None:
            with urllib.request.urlopen(url + "events", timeout=60) as stream:
                self._opened.set()
                while not self._closed.is_set() and stream.readline():
                    pass


def median_interval(values: list[float]) -> tuple[float, float]:
    """A distribution-free interval of the median with at least 95% coverage (order statistics of a binomial
    with p = 1/2); the whole range when there are too few values for one (fewer than 6)."""
    ordered, n = sorted(values), len(values)
    below = 0.0  # P(Binomial(n, 1/2) < k)
    k = 0
    while k < n and below + math.comb(n, k) / 2**n <= 0.025:
        below += math.comb(n, k) / 2**n
        k += 1
    if k == 0:
        return ordered[0], ordered[-1]
    return ordered[k - 1], ordered[n - k]


def page_cost(seconds: float, trials_per_s: float = 200.0) -> float:
    """The browser's CPU seconds per second while it shows a page fed, with no run beside it, by a hub that
    gains `trials_per_s` herding trials a second and a new board whenever the page wants one."""
    import numpy as np

    from launch.live.hub import LiveHub
    from launch.live.server import LiveServer
    from world_server.domains import make

    env, rng = make("herding"), np.random.default_rng(0)
    _, infos = env.reset(seed=1)
    frames = [env.text()]
    while env.agents:
        _, _, _, _, infos = env.step({a: int(rng.choice(np.flatnonzero(infos[a]["action_mask"]))) for a in env.agents})
        frames.append(env.text())
    hub = LiveHub({"domain": "herding"}, "herding", None)
    stop = threading.Event()

    def feed() -> None:
        trial = 0
        while not stop.wait(0.1):
            for _ in range(round(trials_per_s / 10)):
                trial += 1
                hub.trial(0, trial, float(rng.random() < 0.5), trial)
            if hub.wants_board():
                hub.board(0, trial, frames, "failure")

    viewer = Viewer("browser")
    with LiveServer(hub) as server:
        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        viewer.open(server.url)
        stop.wait(2.0)  # the page's first load is not part of the steady cost
        before = browser_cpu_s()
        stop.wait(seconds)
        used = viewer.close() - before
        stop.set()
        feeder.join()
    viewer.stop()
    return used / seconds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int, default=12, help="A/B pairs (default 12)")
    p.add_argument("--page", choices=["browser", "events"], default="browser", help="what has the page open")
    p.add_argument(
        "--page-cost",
        type=float,
        default=None,
        metavar="SECONDS",
        help="no runs: the browser's CPU s per s showing a page fed 200 trials/s and boards, over SECONDS",
    )
    p.add_argument("run_args", nargs="*", help="the `falconet run` arguments after `--`")
    args = p.parse_args(argv)
    if args.page_cost is not None:
        cost = page_cost(args.page_cost)
        print(f"browser cpu s per s with the page open: {cost:.3f} (load {os.getloadavg()[0]:.2f})")
        return 0
    if not args.run_args:
        p.error("give the `falconet run` arguments after `--` (or --page-cost SECONDS)")
    if args.pairs < 1:
        raise SystemExit(f"--pairs must be >= 1, got {args.pairs}")
    ratios: dict[str, list[float]] = {"env steps/s": [], "run's cpu s": []}
    browser: list[float] = []
    viewer = Viewer(args.page)
    with tempfile.TemporaryDirectory() as tmp:
        for pair in range(args.pairs):
            order = [True, False] if pair % 2 == 0 else [False, True]
            got = {live: run_once(args.run_args, live, viewer, Path(tmp) / f"p{pair}-{live}") for live in order}
            (rate, cpu, page_cpu), (plain_rate, plain_cpu, _) = got[True], got[False]
            ratios["env steps/s"].append(rate / plain_rate)
            ratios["run's cpu s"].append(cpu / plain_cpu)
            browser.append(page_cpu)
            print(
                f"pair {pair + 1}: env steps/s live {rate:6.0f} plain {plain_rate:6.0f} ratio {rate / plain_rate:.3f} | "
                f"run's cpu s live {cpu:5.2f} plain {plain_cpu:5.2f} ratio {cpu / plain_cpu:.3f} | "
                f"{args.page} cpu s {page_cpu:4.2f} | load {os.getloadavg()[0]:.2f}",
                flush=True,
            )
    viewer.stop()
    for what, values in ratios.items():
        low, high = median_interval(values)
        interval = "95% interval" if len(values) >= 6 else "range (too few pairs for a 95% interval)"
        print(
            f"{what}: median ratio live/plain {statistics.median(values):.3f} ({interval} {low:.3f}-{high:.3f}; "
            f"min {min(values):.3f}, max {max(values):.3f}) over {len(values)} pairs"
        )
    print(f"{args.page} cpu s while the page was open: median {statistics.median(browser):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
