"""The command line: `falconet run` distributed options (the supervision flags reach DistributedOptions, bad
values or a run the wire cannot carry are refused with exit status 2 before anything starts: no router, no
process, no OUT directory), the typed KEY=VALUE grammar of --option and --param, the exit codes of every
program, the session flags and defaults they share, and the Python API of docs/api.md."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import pytest

import agent_node.node
import launch
import launch.api
import launch.distributed
import policy_store.service
import world_server
import world_server.server
from launch.api import RunResult
from launch.cli import build_parser, main
from launch.config import RunConfig, parse_option, parse_param
from launch.router import free_port
from wire.cli import DEFAULTS, Exit
from wire.codec import MAX_NUMBER, MAX_SEED, MAX_STATE_DIM

pytestmark = pytest.mark.timeout(30)


def _run(tmp_path: Path, *extra: str) -> list[str]:
    return ["run", "echo", "--option", "n_agents=3", "--trials", "2", "--out", str(tmp_path / "out"), *extra]


def test_supervision_flags_reach_the_distributed_options(tmp_path, monkeypatch):
    seen = {}

    class Captured(Exception):
        pass

    def capture(config, options, stream=None, live=None):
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


# ------------------------------------------------------------------------------ the KEY=VALUE grammar


@pytest.mark.parametrize(
    "domain, text, expected",
    [
        ("herding", "sheep_model=nearest", ("sheep_model", "nearest")),
        ("herding", "corral=3,9", ("corral", (3, 9))),
        ("herding", "sigma=3", ("sigma", 3.0)),
        ("traffic", "map_path=traffic2.txt", ("map_path", "traffic2.txt")),
        ("traffic", "map_path=none", ("map_path", None)),
        ("minefield", "n_mines=15", ("n_mines", 15)),
        ("minefield", " size = 12 ", ("size", 12)),
    ],
)
def test_options_parse_as_the_type_of_the_worlds_keyword(domain, text, expected):
    key, value = parse_option(domain, text)
    assert (key, value) == expected and type(value) is type(expected[1])


@pytest.mark.parametrize(
    "text, expected",
    [
        ("rho=0.2,0.2,0.9", ("rho", (0.2, 0.2, 0.9))),
        ("eta=1", ("eta", 1.0)),
        ("bounded=false", ("bounded", False)),
        ("readout=midpoint", ("readout", "midpoint")),
        ("td_rule=sarsa", ("td_rule", "sarsa")),
    ],
)
def test_params_parse_as_the_type_of_the_fieldparams_field(text, expected):
    assert parse_param(text) == expected


def test_options_and_params_reach_the_run_config(tmp_path, monkeypatch):
    seen = _capture_run(monkeypatch)
    map_path = tmp_path / "traffic2.txt"
    map_path.write_text((Path(world_server.__file__).parent / "domains/maps/traffic_default.txt").read_text())
    argv = ["run", "traffic", "--mode", "inprocess", "--trials", "5", "--out", str(tmp_path / "out")]
    assert main([*argv, "--option", f"map_path={map_path}", "--param", "rho=0.2,0.2,0.8"]) == Exit.OK
    config = seen["config"]
    assert config.domain_options == {"map_path": str(map_path)} and config.params.rho == (0.2, 0.2, 0.8)


def test_the_herding_defaults_and_presets_reach_the_run_config(tmp_path, capsys, monkeypatch):
    """Herding runs default to the encircling sheep in ego frames on the generalising field (NAM: a TD rate that
    settles and an exploration floor of 0.03; joint: team weight 1, no team part, initial Q 0.1, a constant rate
    and the floor 0.02); --preset sets named options and parameters under those given; an unknown preset, or
    one of another domain, exits 2 naming it."""
    argv = ["run", "herding", "--mode", "inprocess", "--trials", "2", "--out", str(tmp_path / "out")]
    seen = _capture_run(monkeypatch)
    assert main(argv) == Exit.OK
    nam = seen["config"]
    assert nam.world_options == {"sheep_model": "encircle", "frame": "ego", "team_weight": 0.25, "team": "nam"}
    assert nam.params.rho == (0.85, 1.0, 0.0) and nam.params.value_learning == "move"
    assert (nam.params.eta, nam.params.eta_decay, nam.params.eta_min, nam.params.epsilon_min) == (0.1, 2e-5, 0.05, 0.03)
    assert main([*argv, "--sensing", "joint"]) == Exit.OK
    joint = seen["config"]
    assert joint.world_options["team_weight"] == 1.0
    assert joint.params == nam.params.replace(initial_q=0.1, eta_decay=0.0, eta_min=0.0, epsilon_min=0.02)
    assert main([*argv, "--preset", "flee", "--preset", "exact-table", "--option", "team_weight=0.5"]) == Exit.OK
    old = seen["config"]
    assert old.world_options == {"sheep_model": "flee", "frame": "world", "team_weight": 0.5, "team": "nam"}
    assert old.params.rho == (1.0, 1.0, 1.0) and old.params.value_learning == "widen" and old.params.eta == 0.2
    assert old.params.eta_decay == 0.0  # the exact table's rate is constant
    assert main([*argv, "--preset", "exact-table", "--param", "eta=0.3"]) == Exit.OK
    assert seen["config"].params.eta == 0.3 and seen["config"].params.rho == (1.0, 1.0, 1.0)
    assert main([*argv, "--preset", "nope"]) == Exit.USAGE
    assert "unknown preset 'nope'; choose from exact-table, flee" in capsys.readouterr().err
    assert main(["run", "minefield", "--mode", "inprocess", "--preset", "flee"]) == Exit.USAGE
    assert "--preset flee: a preset of herding, not of minefield" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, words",
    [
        (["--option", "n_mines=abc"], ["--option n_mines: expected int, got 'abc'"]),
        (["--option", "size=1.5"], ["--option size: expected int"]),
        (["--param", "rho=x"], ["--param rho: expected 3 comma-separated floats", "got 'x'"]),
        (["--param", "rho=0.2,0.9"], ["--param rho: expected 3 comma-separated floats"]),
        (["--param", "bounded=2"], ["--param bounded: expected true or false"]),
        (["--param", "readout=top"], ["--param readout: expected one of lower, midpoint"]),
        (["--option", "mines=3"], ["minefield has no option 'mines'", "known: max_steps, n_mines, size"]),
        (["--param", "vigilance=1"], ["unknown parameter 'vigilance'", "known: alpha, beta"]),
        (["--option", "n_mines"], ["--option takes KEY=VALUE, got 'n_mines'"]),
    ],
)
def test_a_bad_value_or_key_exits_2_naming_the_option_and_type(tmp_path, capsys, args, words):
    argv = ["run", "minefield", "--mode", "inprocess", "--trials", "2", "--out", str(tmp_path / "out")]
    assert main([*argv, *args]) == Exit.USAGE
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert not (tmp_path / "out").exists()


def test_the_sensing_choice_is_not_an_option_and_team_is_its_other_spelling(tmp_path, capsys, monkeypatch):
    argv = ["run", "herding", "--mode", "inprocess", "--trials", "2", "--out", str(tmp_path / "out")]
    assert main([*argv, "--option", "team=cat"]) == Exit.USAGE
    assert "the sensing choice is --sensing" in capsys.readouterr().err
    seen = _capture_run(monkeypatch)
    for flag in ("--team", "--sensing"):
        assert main([*argv, flag, "cat"]) == Exit.OK
        assert seen["config"].sensing == "cat" and seen["config"].world_options["team"] == "cat"


# ------------------------------------------------------------------------------ exit codes


def _capture_run(monkeypatch) -> dict:
    """Replace launch.api.run by one that records its config and returns an empty result."""
    seen: dict = {}

    def fake_run(config, distributed=None, checkpoint_every=100, resume=False, live=None):
        seen["config"] = config
        summary = {"final_success": 0.0, "trials_to_80": None, "nodes_total_final": 0.0, "wall_s": 0.0}
        return RunResult(config, summary, [], Path(config.out))

    monkeypatch.setattr(launch.api, "run", fake_run)
    return seen


def test_interrupted_and_failed_runs_have_their_exit_codes(tmp_path, monkeypatch):
    def interrupted(*_args, **_kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(launch.api, "run", interrupted)
    assert main(["run", "minefield", "--mode", "inprocess", "--out", str(tmp_path / "a")]) == Exit.INTERRUPTED == 130

    def failed(*_args, **_kw):
        raise launch.distributed.RunFailed("the world server failed")

    monkeypatch.undo()
    monkeypatch.setattr(launch.distributed, "run_distributed", failed)
    assert main(_run(tmp_path)) == Exit.FAILED == 1


@pytest.mark.parametrize(
    "argv",
    [
        ["world", "--domain", "nowhere", "--run", "r"],
        ["world", "--domain", "echo", "--options", "{bad", "--run", "r"],
        ["world", "--domain", "echo", "--options", '{"n_agents": 0}', "--run", "r"],
        ["world", "--domain", "echo", "--run", "r", "--resume"],
        ["store", "--agents", "a,b", "--sharing", "{bad", "--run", "r"],
        ["store", "--agents", "a", "--params", '{"eta": 7}', "--run", "r"],
        ["agent", "--id", "a/b", "--run", "r"],
        ["agent", "--id", "a", "--run", "r", "--store-wait", "-1"],
        ["router", "--run", "a/b"],
    ],
)
def test_services_refuse_bad_arguments_with_exit_2(argv):
    assert main(argv) == Exit.USAGE


@pytest.mark.parametrize("argv", [["world", "--run", "r"], ["agent", "--join-timeout", "x", "--id", "a", "--run", "r"]])
def test_services_refuse_bad_flags_with_exit_2(argv):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == Exit.USAGE


def test_a_service_that_cannot_reach_its_router_exits_1():
    port = free_port()
    argv = ["agent", "--id", "a", "--run", "r", "--connect", f"tcp/127.0.0.1:{port}", "--connect-timeout", "0.2"]
    assert main(argv) == Exit.FAILED


# ------------------------------------------------------------------------------ the shared spine

SESSION_FLAGS = ("--connect", "--listen", "--zenoh-config", "--connect-timeout", "--run", "--log-level")


@pytest.mark.parametrize("command", ["world", "store", "agent", "router", "run"])
def test_every_command_takes_the_session_flags(capsys, command):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == Exit.OK
    out = capsys.readouterr().out
    assert out.startswith(f"usage: falconet {command}"), out
    assert all(flag in out for flag in SESSION_FLAGS), out


def test_every_program_takes_its_defaults_from_one_table():
    world = world_server.server.build_parser().parse_args(["--domain", "echo", "--run", "r"])
    agent = agent_node.node.build_parser().parse_args(["--id", "a", "--run", "r"])
    store = policy_store.service.build_parser().parse_args(["--agents", "a", "--run", "r"])
    launcher = build_parser().parse_args(["run", "echo"])
    assert world.join_timeout == agent.join_timeout == launcher.join_timeout == DEFAULTS.join_timeout
    assert world.action_timeout == launcher.action_timeout == DEFAULTS.action_timeout
    assert world.rejoin_timeout == DEFAULTS.rejoin_timeout and agent.store_wait == DEFAULTS.store_wait
    assert launcher.rejoin_timeout == DEFAULTS.supervised_rejoin_timeout
    assert launcher.store_wait == DEFAULTS.supervised_store_wait
    assert store.snapshot_interval == DEFAULTS.snapshot_interval
    assert world.connect_timeout == agent.connect_timeout == launcher.connect_timeout == DEFAULTS.connect_timeout
    assert world.trials == launcher.trials == DEFAULTS.trials
    options = launch.distributed.DistributedOptions()
    assert (options.join_timeout, options.rejoin_timeout, options.store_wait, options.max_restarts) == (
        DEFAULTS.join_timeout,
        DEFAULTS.supervised_rejoin_timeout,
        DEFAULTS.supervised_store_wait,
        DEFAULTS.max_restarts,
    )


# ------------------------------------------------------------------------------ the Python API


def test_the_api_example_runs_and_returns_a_result(tmp_path, monkeypatch):
    """The first example of docs/api.md, as a notebook user pastes it (minefield, in-process)."""
    text = (Path(__file__).parents[1] / "docs" / "api.md").read_text()
    example = re.findall(r"```python\n(.*?)```", text, re.S)[0]
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(example, namespace)
    result = namespace["result"]
    assert isinstance(result, RunResult) and result.out == Path("results/notebook-minefield")
    assert [s.seed for s in result.seeds] == [0, 1] and [len(s.rows) for s in result.seeds] == [40, 40]
    assert 0.0 <= result.final_success <= 1.0 and result.nodes_total_final > 0
    summary = json.loads((tmp_path / "results/notebook-minefield/summary.json").read_text())
    assert summary["final_success"] == result.final_success and summary["trials"] == 40
    assert summary["domain_options"] == {"n_mines": 10}


def test_the_api_runs_the_same_trials_as_the_cli(tmp_path, capsys):
    common = dict(domain="minefield", trials=30, mode="inprocess", param_overrides={"eta": 0.3})
    result = launch.run(RunConfig(**common, out=str(tmp_path / "api")))
    argv = ["run", "minefield", "--mode", "inprocess", "--trials", "30", "--param", "eta=0.3"]
    assert main([*argv, "--out", str(tmp_path / "cli")]) == Exit.OK
    with open(tmp_path / "cli" / "trials.csv", newline="") as fh:
        cli_rows = [
            (int(r["trial"]), float(r["success"]), int(r["steps"]), int(r["nodes"])) for r in csv.DictReader(fh)
        ]
    assert cli_rows == [(r.trial, r.success, r.steps, r.nodes) for r in result.seeds[0].rows]
