"""Headless Chromium for looking at the live view: Debian's chromium driven by Playwright (the tests, the
benchmark). Playwright never downloads a browser here; it launches the system's."""

from __future__ import annotations

from typing import Any

CHROMIUM = "/usr/bin/chromium"
# As root and without the background-networking flags, Chromium's own connections are refused and it stalls.
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def headless_context(playwright: Any, profile_dir: str, **options: Any) -> Any:
    """A persistent browser context of the system's Chromium with a fresh profile in `profile_dir` (the
    user-data dir must be given this way: Chromium refuses it as a flag under Playwright)."""
    return playwright.chromium.launch_persistent_context(
        profile_dir, executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True, **options
    )
