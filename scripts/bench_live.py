"""Does the live view slow a run? Env steps/s of `falconet run ... --live 0` with the page open, against the
same run without --live, in A/B pairs (docs/live.md, "Cost").

Each run is its own `falconet run` process; the pairs alternate which goes first, so a drift of the machine's
speed hits both sides alike. The page is a headless Chromium (Playwright driving /usr/bin/chromium) or, with
`--page events`, a plain reader of the event stream. Prints each pair's env_steps_per_s (from summary.json) and
the CPU seconds of the run's own process (the page's browser is not in them), and the median ratios live / plain.

    python scripts/bench_live.py --pairs 5 -- herding --trials 300 --mode inprocess
"""

from __future__ import annotations

import argparse
import json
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


def run_once(run_args: list[str], live: bool, viewer: Viewer, out: Path) -> tuple[float, float]:
    """One run; returns its env_steps_per_s and the CPU seconds (user + system) of its process."""
    cmd = [sys.executable, "-m", "launch", "run", *run_args, "--out", str(out), *(["--live", "0"] if live else [])]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    lines: list[str] = []
    if live:
        for line in proc.stderr:
            lines.append(line)
            found = re.search(r"live view at (\S+)", line)
            if found:
                viewer.open(found.group(1))
                break
    lines.extend(proc.stderr)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{''.join(lines[-20:])}")
    if live:
        viewer.close()
    return float(json.loads((out / "summary.json").read_text())["env_steps_per_s"]), usage.ru_utime + usage.ru_stime


class Viewer:
    """What has the page open, in a thread of its own: a headless Chromium started once, before the first run
    (so that both sides of a pair run beside the same idle browser and only the open page differs), or a plain
    reader of the event stream."""

    def __init__(self, page: str) -> None:
        self.page = page
        self._urls: queue.Queue[str | None] = queue.Queue()
        self._opened, self._closed, self._started = threading.Event(), threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._browse if page == "browser" else self._read, daemon=True)
        self._thread.start()
        self._started.wait(120)

    def open(self, url: str) -> None:
        self._opened.clear()
        self._closed.clear()
        self._urls.put(url)
        self._opened.wait(60)

    def close(self) -> None:
        self._closed.set()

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
                tab.goto(url)
                self._opened.set()
                while not self._closed.wait(0.05):  # serve Playwright's events while the page is open
                    tab.wait_for_timeout(50)
                tab.close()
            context.close()

    def _read(self) -> None:
        self._started.set()
        while (url := self._urls.get()) is not None:
            with urllib.request.urlopen(url + "events", timeout=60) as stream:
                self._opened.set()
                while not self._closed.is_set() and stream.readline():
                    pass


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int, default=5, help="A/B pairs (default 5)")
    p.add_argument("--page", choices=["browser", "events"], default="browser", help="what has the page open")
    p.add_argument("run_args", nargs="+", help="the `falconet run` arguments after `--`")
    args = p.parse_args(argv)
    ratios: dict[str, list[float]] = {"steps/s": [], "cpu s": []}
    viewer = Viewer(args.page)
    with tempfile.TemporaryDirectory() as tmp:
        for pair in range(args.pairs):
            order = [True, False] if pair % 2 == 0 else [False, True]
            got = {live: run_once(args.run_args, live, viewer, Path(tmp) / f"p{pair}-{live}") for live in order}
            (rate, cpu), (plain_rate, plain_cpu) = got[True], got[False]
            ratios["steps/s"].append(rate / plain_rate)
            ratios["cpu s"].append(cpu / plain_cpu)
            print(
                f"pair {pair + 1}: env steps/s live {rate:6.0f} plain {plain_rate:6.0f} ratio {rate / plain_rate:.3f} | "
                f"run's cpu s live {cpu:6.1f} plain {plain_cpu:6.1f} ratio {cpu / plain_cpu:.3f}",
                flush=True,
            )
    viewer.stop()
    for what, values in ratios.items():
        print(
            f"{what}: median ratio live/plain {statistics.median(values):.3f} "
            f"(min {min(values):.3f}, max {max(values):.3f}) over {len(values)} pairs"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
