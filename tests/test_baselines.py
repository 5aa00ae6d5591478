"""`falconet baselines`: the command runs tiny measurements of herding and traffic, prints the table, writes its
JSON, and refuses bad input with exit status 2."""

import json

import pytest

from launch.cli import main
from wire.cli import Exit

pytestmark = pytest.mark.timeout(60)


def test_herding_baselines_table_and_json(tmp_path, capsys):
    out = tmp_path / "b" / "herding.json"
    argv = ["baselines", "herding", "--trials", "3", "--first-seed", "20000"]
    assert main([*argv, "--json", str(out), "--replay", str(tmp_path / "team.png")]) == Exit.OK
    assert (tmp_path / "team.png").stat().st_size > 0
    report = json.loads(out.read_text())
    assert report["trials"] == 3 and report["first_seed"] == 20_000
    assert report["options"] == {"sheep_model": "encircle", "frame": "ego", "team_weight": 0.25}  # the default game
    rows = {r["policy"]: r for r in report["rows"]}
    assert set(rows) == {"stay", "random", "lone", "team", "ego-shared", "flee-policy"}
    for row in rows.values():
        assert row["success"] + row["escape"] + row["timeout"] == pytest.approx(1.0)
        assert row["success"] == max(row["variants"].values())
    assert rows["stay"]["timeout"] == 1.0 and len(rows["lone"]["variants"]) == 9
    printed = capsys.readouterr().out
    assert "| policy | success | corralled | escape | timeout |" in printed and "| team |" in printed


def test_herding_baselines_of_a_bigger_world(tmp_path):
    """The world options reach the policies over the default game: 6 shepherds, 2 fleeing sheep on a 24 field;
    the fleeing sheep's policy corrals sheep there, the stay policy none; lone still tries the first three
    shepherds."""
    out = tmp_path / "big.json"
    argv = ["baselines", "herding", "--trials", "4", "--json", str(out), "--option", "sheep_model=flee"]
    assert main([*argv, "--option", "shepherds=6", "--option", "sheep=2", "--option", "size=24"]) == Exit.OK
    report = json.loads(out.read_text())
    assert report["options"] == {"sheep_model": "flee", "frame": "ego", "team_weight": 0.25} | {
        "shepherds": 6,
        "sheep": 2,
        "size": 24,
    }
    rows = {r["policy"]: r for r in report["rows"]}
    assert rows["stay"]["corralled"] == 0.0 and rows["flee-policy"]["corralled"] >= 0.5
    assert rows["flee-policy"]["success"] <= rows["flee-policy"]["corralled"]
    assert len(rows["lone"]["variants"]) == 9


def test_traffic_baselines(tmp_path, capsys):
    out = tmp_path / "traffic.json"
    assert main(["baselines", "traffic", "--trials", "2", "--vehicles", "2", "--json", str(out)]) == Exit.OK
    rows = {r["policy"]: r for r in json.loads(out.read_text())["rows"]}
    assert set(rows) == {"random", "shortest", "avoiding", "random-alone"}
    assert rows["avoiding"]["vehicles"] == 2 and rows["random-alone"]["vehicles"] == 1
    assert rows["avoiding"]["success"] == 1.0
    assert "| avoiding |" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv,message",
    [
        (["baselines", "minefield"], "no baselines for 'minefield'"),
        (["baselines", "herding", "--trials", "0"], "--trials"),
        (["baselines", "herding", "--option", "sheep_model=wolf", "--trials", "1"], "sheep_model"),
        (["baselines", "herding", "--option", "colour=red"], "no option 'colour'"),
        (["baselines", "herding", "--option", "shepherds=40"], "shepherds must be in 3..32"),
        (["baselines", "traffic", "--replay", "x.gif"], "herding option"),
    ],
)
def test_bad_baselines_input(argv, message, capsys):
    assert main(argv) == Exit.USAGE
    assert message in capsys.readouterr().err
