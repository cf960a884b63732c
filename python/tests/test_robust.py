"""Initial-state sets from Python: `evaluate`/`optimise` with `x0_set` and `aggregate` equal the
command with `--x0-set FILE` bit for bit; overrides go through the scenario files' validation."""

import pickle

import numpy as np
import pytest

import obsloop
from conftest import ROOT, assert_bitwise, cli_json, run_cli

SET = np.array([[4.0, 4.0], [3.0, -2.0], [-2.5, 4.5]])


def set_file(tmp_path, body):
    path = tmp_path / "set.toml"
    path.write_text(body)
    return str(path)


@pytest.mark.parametrize("aggregate", ["mean", "max", "cvar:0.5"])
def test_evaluate_with_a_set_equals_the_cli_bitwise(cli, tmp_path, aggregate):
    rows = ", ".join(f"[{float(a)!r}, {float(b)!r}]" for a, b in SET)
    path = set_file(tmp_path, f'x0_set = [{rows}]\naggregate = "{aggregate}"\n')
    ref = cli_json(cli, "evaluate", "--x0-set", path)
    got = obsloop.evaluate("holonomic", x0_set=SET, aggregate=aggregate)
    assert_bitwise(got, ref)
    s = got["x0_set"]
    assert s["count"] == 3 and s["per_start"]["x0"].tobytes() == SET.tobytes()
    assert s["j_spread"]["max"] == s["per_start"]["j"].max()
    # The same through a Scenario that carries the set, and after pickling it.
    sc = obsloop.Scenario("holonomic").with_x0_set(SET, aggregate)
    assert sc.x0_set.tobytes() == SET.tobytes() and sc.cost["aggregate"] == aggregate
    assert_bitwise(obsloop.evaluate(sc), ref)
    back = pickle.loads(pickle.dumps(sc))
    assert_bitwise(obsloop.evaluate(back), ref)


def test_a_sampled_set_equals_the_cli_and_optimise_reports_it(cli, tmp_path):
    ball = {"kind": "ball", "radius": 1.5, "count": 4, "seed": 3}
    path = set_file(tmp_path, 'x0_set = { kind = "ball", radius = 1.5, count = 4, seed = 3 }\n')
    assert_bitwise(obsloop.evaluate("holonomic", x0_set=ball), cli_json(cli, "evaluate", "--x0-set", path))
    flags = ["--restarts", "0", "--max-iterations", "20"]
    ref = cli_json(cli, "optimise", "--x0-set", path, "--aggregate", "max", *flags)
    got = obsloop.optimise("holonomic", x0_set=ball, aggregate="max", restarts=0, max_iterations=20)
    ref.pop("elapsed_s"), got.pop("elapsed_s")
    assert_bitwise(got, ref)
    assert got["j"] == got["x0_set"]["j"]
    assert got["x0_set"]["aggregate"] == "max"


@pytest.mark.parametrize(
    "x0_set,aggregate,message",
    [
        ([[4.0, 4.0], [1.0]], None, "cost.x0_set[1]: expected 2 values, got 1"),
        ([[4.0, float("nan")]], None, "cost.x0_set[0][1]: NaN is not finite"),
        ({"kind": "box", "lo": [1, 1], "hi": [2, 2], "count": 0}, None, "cost.x0_set.count"),
        ([[4.0, 4.0]], "cvar:1.5", "cost.aggregate: cvar: the level must lie in (0, 1)"),
        (None, "max", "cost.aggregate: only used with cost.x0_set"),
    ],
)
def test_a_bad_set_is_a_value_error_naming_the_field(x0_set, aggregate, message):
    with pytest.raises(ValueError) as e:
        obsloop.evaluate("holonomic", x0_set=x0_set, aggregate=aggregate)
    assert message in str(e.value)


def test_overrides_equal_the_edited_file(cli, tmp_path):
    text = (ROOT / "scenarios" / "holonomic.toml").read_text()
    edited = tmp_path / "edited.toml"
    edited.write_text(text.replace("w = 50.0", "w = 20.0").replace("alpha = 3.0", "alpha = 2.0"))
    sc = obsloop.Scenario("holonomic").with_overrides({"cost": {"w": 20.0, "alpha": 2.0}})
    assert sc.cost["w"] == 20.0 and sc.cost["alpha"] == 2.0
    assert_bitwise(obsloop.evaluate(sc), cli_json(cli, "evaluate", "--scenario", str(edited)))
    # Another measurement kind replaces the table whole (each kind has its own keys).
    auv = obsloop.Scenario("auv-range")
    moved = auv.with_overrides({"measurement": {"kind": "range", "beacons": [[3.0, -3.0]], "noise_std": [0.01]}})
    assert obsloop.evaluate(moved)["j"] != obsloop.evaluate(auv)["j"]
    with pytest.raises(ValueError) as e:
        auv.with_overrides({"measurement": {"beacons": [[3.0]]}})
    assert "measurement.beacons" in str(e.value)
    with pytest.raises(ValueError) as e:
        sc.with_overrides({"cost": {"w": None}})
    assert "cost.w" in str(e.value)
