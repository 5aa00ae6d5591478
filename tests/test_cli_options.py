"""`falconet run` distributed options: the supervision flags reach DistributedOptions, and bad values or a run
the wire cannot carry are refused with exit status 2 before anything starts (no router, no process, no
OUT directory)."""

from __future__ import annotations

from pathlib import Path

import pytest

import launch.distributed
from launch.cli import main
from launch.config import RunConfig
from wire.codec import MAX_NUMBER, MAX_SEED, MAX_STATE_DIM

pytestmark = pytest.mark.timeout(30)


def _run(tmp_path: Path, *extra: str) -> list[str]:
    return ["run", "echo", "--option", "n_agents=3", "--trials", "2", "--out", str(tmp_path / "out"), *extra]


def test_supervision_flags_reach_the_distributed_options(tmp_path, monkeypatch):
    seen = {}

    class Captured(Exception):
        pass

    def capture(config, options, stream=None):
        seen["options"] = options
        raise Captured

    monkeypatch.setattr(launch.distributed, "run_distributed", capture)
    with pytest.raises(Captured):
        main(
            _run(
                tmp_path,
                "--max-restarts",
                "0",
                "--restart-backoff",
                "0.25",
                "--rejoin-timeout",
                "7",
                "--store-wait",
                "0",
            )
        )
    o = seen["options"]
    assert (o.max_restarts, o.restart_backoff, o.rejoin_timeout, o.store_wait) == (0, 0.25, 7.0, 0.0)
    with pytest.raises(Captured):
        main(_run(tmp_path))
    o = seen["options"]
    assert (o.max_restarts, o.restart_backoff, o.rejoin_timeout, o.store_wait) == (3, 0.5, 30.0, 30.0)


@pytest.mark.parametrize(
    "flag, value",
    [
        ("--max-restarts", "-1"),
        ("--restart-backoff", "0"),
        ("--restart-backoff", "-0.5"),
        ("--restart-backoff", "nan"),
        ("--rejoin-timeout", "-1"),
        ("--rejoin-timeout", "inf"),
        ("--store-wait", "-0.1"),
        ("--store-wait", "nan"),
    ],
)
def test_bad_supervision_values_are_refused_before_anything_starts(tmp_path, capsys, flag, value):
    assert main(_run(tmp_path, flag, value)) == 2
    err = capsys.readouterr().err
    assert f"error: {flag} must be" in err and value in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "extra, words",
    [
        # echo's state is n_actions floats: one more than the wire carries
        (
            ["--option", f"n_actions={MAX_STATE_DIM + 1}"],
            ["cannot run distributed", f"state of {MAX_STATE_DIM + 1}", f"at most {MAX_STATE_DIM}"],
        ),
        (["--trials", str(MAX_NUMBER + 1)], ["--trials must be at most", str(MAX_NUMBER)]),
        (
            ["--first-seed", str(MAX_SEED), "--seeds", "2"],
            ["--first-seed + --seeds - 1 must be at most", str(MAX_SEED)],
        ),
    ],
    ids=["state-too-large", "trials-too-many", "seed-too-large"],
)
def test_runs_beyond_the_wire_limits_fail_before_any_process_starts(tmp_path, capsys, extra, words):
    assert main(_run(tmp_path, *extra)) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert not (tmp_path / "out" / "logs").exists() and not (tmp_path / "out").exists()


def test_the_wire_limits_bind_the_distributed_mode_only():
    """The same state size is a valid in-process run: there is no wire to carry it."""
    config = RunConfig(domain="echo", mode="inprocess", domain_options={"n_actions": MAX_STATE_DIM + 1})
    assert config.world_options["n_actions"] == MAX_STATE_DIM + 1
