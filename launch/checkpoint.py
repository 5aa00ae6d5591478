"""Checkpoints of in-process runs: `falconet run ... --resume OUT` continues an interrupted run.

What a run keeps under its output directory OUT:

- `OUT/run.json`: the run's configuration, written when a fresh run starts (a distributed run adds its base
  run name, `run`). `--resume` refuses a command whose configuration contradicts it (`read_run`,
  `check_resume`; the distributed launcher checks its seeds' rows files itself, launch.distributed).
- `OUT/checkpoint/seed<k>/state.ckpt`: all that seed k's run carries from one trial to the next, taken at a
  trial boundary: trials done, env step and decision totals, the seconds elapsed, every learner's
  `TDFalconLearner.state()` (epsilon, RNG state) and every field's `CognitiveField.to_bytes()`. One msgpack
  envelope (format, version, SHA-256 of the payload) written atomically (temporary file, fsync, os.replace),
  so a checkpoint is the old one or the new one, never a mix; a corrupt or truncated one is a
  `CheckpointError` naming the file, never loaded.
- `OUT/checkpoint/seed<k>/rows.csv`: that seed's trial rows so far (the trials.csv columns), appended and
  fsynced before each state.ckpt; only its first `trial` rows count (a crash between the two leaves extra
  rows, which the next checkpoint drops). An append that fails (a full disk) is truncated away again, and the
  error names the file and the free space.

Nothing else needs saving: the world is reseeded at every reset with `trial_seed(seed, trial)` (it carries
no randomness across trials), and a learner holds nothing between trials besides epsilon and its RNG.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from typing import Any

from launch.config import SENSING_OPTION, RunConfig
from launch.results import TRIAL_COLUMNS, TrialsCsvRow, trial_values
from policy_store.field import CognitiveField, SnapshotError, seal, unseal
from policy_store.wal import write_atomic, write_failed
from wire.cli import DEFAULTS

RUN_FILE = "run.json"
CHECKPOINT_DIR = "checkpoint"
STATE_FILE = "state.ckpt"
ROWS_FILE = "rows.csv"
FORMAT = "falconet.checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint or run.json is missing, corrupt, truncated, or does not belong to this run."""


@dataclass(frozen=True)
class Checkpointing:
    """How often a run checkpoints (every `every` trials, >= 1; also after a seed's last trial and when
    SIGINT/SIGTERM stops it), and whether it continues from the checkpoints already in its directory."""

    every: int = DEFAULTS.checkpoint_every
    resume: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.every, bool) or not isinstance(self.every, int) or self.every < 1:
            raise ValueError(f"--checkpoint-every must be a positive integer, got {self.every!r}")


def seed_dir(out: str | Path, seed: int) -> Path:
    """The checkpoint directory of seed `seed` of the run in `out`."""
    return Path(out) / CHECKPOINT_DIR / f"seed{seed}"


@dataclass
class SeedState:
    """One seed's run at a trial boundary: trials 1..trial are done and `rows` holds their rows."""

    seed: int
    trial: int
    env_steps: int
    decisions: int
    wall_s: float
    """Seconds the seed has run so far (its wall_s column continues from here)."""
    learners: dict[str, dict[str, Any]]
    """Agent id -> TDFalconLearner.state()."""
    fields: dict[str, CognitiveField]
    rows: list[TrialsCsvRow]


class SeedCheckpoint:
    """The checkpoint directory of one seed: `save` at trial boundaries, `load` to resume."""

    def __init__(self, directory: Path, seed: int) -> None:
        self.directory, self.seed = Path(directory), seed
        self.state_path = self.directory / STATE_FILE
        self.rows_path = self.directory / ROWS_FILE
        self._rows_on_disk: int | None = 0  # rows.csv holds exactly this many rows of ours; None: rewrite it

    def save(self, state: SeedState) -> None:
        """Write `state`: the new rows first (append + fsync), then state.ckpt atomically."""
        self.directory.mkdir(parents=True, exist_ok=True)
        if not self._rows_on_disk:  # fresh, or the file may hold rows past the loaded checkpoint
            write_atomic(self.rows_path, _csv_text(state.rows, header=True).encode())
        elif len(state.rows) > self._rows_on_disk:
            size = self.rows_path.stat().st_size
            try:
                with open(self.rows_path, "a", newline="") as fh:
                    fh.write(_csv_text(state.rows[self._rows_on_disk :], header=False))
                    fh.flush()
                    os.fsync(fh.fileno())
            except OSError as exc:  # a full disk: no partial row may stay for the next append to follow
                try:
                    os.truncate(self.rows_path, size)
                except OSError:
                    self._rows_on_disk = None  # the next save rewrites the file whole
                raise write_failed(exc, self.rows_path) from None
        self._rows_on_disk = len(state.rows)
        write_atomic(self.state_path, _encode(state))

    def load(self) -> SeedState | None:
        """The last checkpoint, or None when this seed has none yet; CheckpointError naming the bad file."""
        if not self.state_path.exists():
            return None
        body = _decode(self.state_path)
        try:
            seed, trial = int(body["seed"]), int(body["trial"])
            env_steps, decisions, wall_s = int(body["env_steps"]), int(body["decisions"]), float(body["wall_s"])
            learners = json.loads(body["learners"])
            blobs = dict(body["fields"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"checkpoint {self.state_path} is malformed: {exc!r}") from None
        if seed != self.seed:
            raise CheckpointError(f"checkpoint {self.state_path} is of seed {seed}, not {self.seed}")
        if trial < 1 or not isinstance(learners, dict):
            raise CheckpointError(
                f"checkpoint {self.state_path} is malformed: trial {trial}, learners {type(learners).__name__}"
            )
        fields = {}
        for name, blob in blobs.items():
            try:
                fields[name] = CognitiveField.from_bytes(blob)
            except SnapshotError as exc:
                raise CheckpointError(f"checkpoint {self.state_path}, field {name!r}: {exc}") from None
        rows = self._read_rows(trial)
        return SeedState(seed, trial, env_steps, decisions, wall_s, learners, fields, rows)

    def _read_rows(self, trial: int) -> list[TrialsCsvRow]:
        """The first `trial` rows of rows.csv, checked to be this seed's trials 1..trial."""
        try:
            with open(self.rows_path, newline="") as fh:
                reader = csv.reader(fh)
                header = next(reader, None)
                raw = list(islice(reader, trial))
                extra = fh.read(1) != ""
        except OSError as exc:
            raise CheckpointError(f"checkpoint rows {self.rows_path} cannot be read: {exc}") from None
        if header != TRIAL_COLUMNS:
            raise CheckpointError(
                f"checkpoint rows {self.rows_path} do not start with the header {','.join(TRIAL_COLUMNS)}"
            )
        if len(raw) < trial:
            raise CheckpointError(
                f"checkpoint rows {self.rows_path} hold {len(raw)} rows, the checkpoint needs "
                f"{trial}: the file is truncated"
            )
        try:
            rows = [
                TrialsCsvRow(int(s), int(t), float(ok), int(st), int(n), float(eps), float(w))
                for s, t, ok, st, n, eps, w in raw
            ]
        except ValueError as exc:
            raise CheckpointError(f"checkpoint rows {self.rows_path} are malformed: {exc}") from None
        if [(r.seed, r.trial) for r in rows] != [(self.seed, t) for t in range(1, trial + 1)]:
            raise CheckpointError(f"checkpoint rows {self.rows_path} are not trials 1..{trial} of seed {self.seed}")
        self._rows_on_disk = None if extra else trial
        return rows


# ---------------------------------------------------------------------- the run: run.json


def run_identity(config: RunConfig) -> dict[str, Any]:
    """What a resumed run must share with the run it continues (plain JSON data): everything that changes
    the trials. Not in it: --trials (it may grow), --workers, --record, --out, the checkpoint interval."""
    identity = {
        "domain": config.domain,
        "mode": config.mode,
        "sharing": config.sharing,
        "first_seed": config.first_seed,
        "seeds": config.seeds,
        "world_options": config.world_options,
        "params": config.params.to_dict(),
    }
    return json.loads(json.dumps(identity, sort_keys=True))


def start_run(config: RunConfig, run: str | None = None) -> None:
    """A fresh run in config.out: drop any earlier run's checkpoints, write run.json (with the distributed
    base run name `run`, if given)."""
    out = Path(config.out)
    if (out / CHECKPOINT_DIR).exists():
        shutil.rmtree(out / CHECKPOINT_DIR)
    write_run(config, run)


def read_run(config: RunConfig) -> dict[str, Any]:
    """config.out's run.json, checked against config: CheckpointError when it is missing or malformed,
    ValueError naming every option that contradicts it."""
    out = Path(config.out)
    path = out / RUN_FILE
    try:
        saved = json.loads(path.read_text())
        identity = saved["identity"]
    except FileNotFoundError:
        what = "in-process" if config.mode == "inprocess" else config.mode
        raise CheckpointError(
            f"--resume {out}: no {path}; the directory holds no {what} run to resume (a run writes it when it starts)"
        ) from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"--resume {out}: {path} is unreadable or malformed ({exc!r})") from None
    diffs = _differences(run_identity(config), identity)
    if diffs:
        raise ValueError(
            f"--resume {out}: this command contradicts the run it resumes ({path}): "
            + "; ".join(diffs)
            + ". Resume with the run's own options."
        )
    return saved


def check_resume(config: RunConfig) -> None:
    """Refuse to resume config.out with a contradicting configuration, or past a seed's --trials; on success
    record the (possibly longer) --trials in run.json. Every seed's checkpoint is validated here, before any
    work; a seed without one starts from trial 1."""
    read_run(config)
    out = Path(config.out)
    for seed in config.seed_list:
        state = SeedCheckpoint(seed_dir(out, seed), seed).load()
        if state is not None and state.trial > config.trials:
            raise ValueError(
                f"--resume {out}: seed {seed} has already played {state.trial} trials, more than "
                f"--trials {config.trials}"
            )
    write_run(config)


def write_run(config: RunConfig, run: str | None = None) -> None:
    """Write config.out/run.json: the run's identity and configuration, and its distributed base run name."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {
        "format": "falconet.run",
        "version": VERSION,
        "identity": run_identity(config),
        "config": config.to_dict(),
        **({"run": run} if run is not None else {}),
    }
    write_atomic(out / RUN_FILE, (json.dumps(record, indent=2) + "\n").encode())


def _differences(ours: dict[str, Any], theirs: dict[str, Any]) -> list[str]:
    """'OPTION: X here, Y in the run' for every entry that differs, named as the command line names it."""
    out = []
    for key in sorted(set(ours) | set(theirs)):
        a, b = ours.get(key), theirs.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            for sub in sorted(set(a) | set(b)):
                if a.get(sub) != b.get(sub):
                    out.append(f"{_option(key, sub)} is {a.get(sub)!r} here, {b.get(sub)!r} in the run")
        elif a != b:
            out.append(f"{_option(key)} is {a!r} here, {b!r} in the run")
    return out


def _option(key: str, sub: str | None = None) -> str:
    if key == "params":
        return f"--param {sub}"
    if key == "world_options":
        if sub == SENSING_OPTION:
            return "--sensing"
        return "--vehicles" if sub == "vehicles" else f"--option {sub}"
    return f"--{key.replace('_', '-')}"


# ---------------------------------------------------------------------- state.ckpt encoding


def _encode(state: SeedState) -> bytes:
    return seal(
        FORMAT,
        VERSION,
        {
            "seed": state.seed,
            "trial": state.trial,
            "env_steps": state.env_steps,
            "decisions": state.decisions,
            "wall_s": state.wall_s,
            "learners": json.dumps(state.learners),  # JSON: RNG states hold integers wider than msgpack's 64 bits
            "fields": {name: f.to_bytes() for name, f in state.fields.items()},
        },
    )


def _decode(path: Path) -> dict[str, Any]:
    try:
        body = unseal(path.read_bytes(), FORMAT, VERSION, "checkpoint", "falconet checkpoint")
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path} cannot be read: {exc}") from None
    except SnapshotError as exc:
        raise CheckpointError(f"checkpoint {path}: {exc}") from None
    if not isinstance(body, dict):
        raise CheckpointError(f"checkpoint {path} is malformed: its payload is not a map")
    return body


def _csv_text(rows: list[TrialsCsvRow], header: bool) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf)
    if header:
        writer.writerow(TRIAL_COLUMNS)
    writer.writerows(map(trial_values, rows))
    return buf.getvalue()
