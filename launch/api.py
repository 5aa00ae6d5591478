"""The Python API of a run: `run(config)` does what `falconet run` does (the CLI calls it), in either mode,
and returns a RunResult; docs/api.md."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from launch.config import RunConfig
from launch.results import SeedResult, write_results
from wire.cli import DEFAULTS

if TYPE_CHECKING:
    from launch.distributed import DistributedOptions
    from launch.live.hub import LiveHub


@dataclass
class RunResult:
    """What a run produced: its summary (summary.json), each seed's trial rows and counts, and where the
    results contract (trials.csv, summary.json, success.png, nodes.png) was written."""

    config: RunConfig
    summary: dict[str, Any]
    seeds: list[SeedResult]
    out: Path

    @property
    def final_success(self) -> float:
        """Mean success over the last tenth of the trials, averaged over seeds."""
        return float(self.summary["final_success"])

    @property
    def trials_to_80(self) -> float | None:
        """Mean over seeds of the first trial whose 100-trial moving success reaches 0.8; None unless every
        seed reaches it."""
        value = self.summary["trials_to_80"]
        return None if value is None else float(value)

    @property
    def nodes_total_final(self) -> float:
        """Committed nodes over all fields after the last trial, averaged over seeds."""
        return float(self.summary["nodes_total_final"])


def run(
    config: RunConfig,
    distributed: DistributedOptions | None = None,
    checkpoint_every: int = DEFAULTS.checkpoint_every,
    resume: bool = False,
    live: LiveHub | None = None,
) -> RunResult:
    """Train `config`'s team on every seed and write the results contract into config.out.

    In-process runs checkpoint each seed every `checkpoint_every` trials into config.out/checkpoint/;
    `resume` continues the interrupted run in config.out (in-process from its checkpoints, distributed from
    its rows files and store snapshots). `distributed` (for config.mode "distributed" only) says how the
    processes reach each other; the default embeds a router on a free loopback port. Raises ValueError for a
    bad configuration, launch.distributed.RunFailed when a distributed run fails, KeyboardInterrupt when
    Ctrl-C or SIGTERM stopped it (a checkpointed run can then be resumed). `live` is the hub of a live view
    (launch.live, docs/live.md) that the run feeds; with it, in-process seeds run one after another here."""
    start = time.perf_counter()
    if config.mode == "distributed":
        seeds = _run_distributed(config, distributed, resume, live)
    else:
        if distributed is not None:
            raise ValueError(f"distributed options given for a run of mode {config.mode!r}")
        from launch.checkpoint import Checkpointing
        from launch.inprocess import run_inprocess

        seeds = run_inprocess(config, Checkpointing(checkpoint_every, resume=resume), live)
    out = Path(config.out)
    info = config.info()
    summary = write_results(out, info, seeds, time.perf_counter() - start)
    return RunResult(config, summary, seeds, out)


def _run_distributed(
    config: RunConfig, options: DistributedOptions | None, resume: bool, live: LiveHub | None
) -> list[SeedResult]:
    from launch.distributed import DistributedOptions, resume_run, run_distributed
    from launch.live.session import bus_feed

    if options is None:
        options = DistributedOptions(run=resume_run(config) if resume else None, resume=resume)
    elif resume and not options.resume:
        options.run, options.resume = resume_run(config, options.run), True
    seeds, worlds = run_distributed(config, options, live=bus_feed(live, config))
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "distributed.json").write_text(json.dumps({"run": options.run, "worlds": worlds}, indent=2) + "\n")
    return seeds


__all__ = ["RunResult", "run"]
