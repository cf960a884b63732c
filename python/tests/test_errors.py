"""Bad input raises ValueError naming the field, with the command's message where it has one."""

import numpy as np
import pytest

import obsloop
from conftest import ROOT, run_cli

HOLONOMIC = (ROOT / "scenarios" / "holonomic.toml").read_text()


def cli_error(cli, *args):
    r = run_cli(cli, *args)
    assert r.returncode == 2, (r.returncode, r.stderr)
    prefix = "obsloop: "
    assert r.stderr.startswith(prefix), r.stderr
    return r.stderr[len(prefix):].strip()


@pytest.mark.parametrize(
    "old,new,field",
    [
        ("noise_std = [0.005]", "noise_std = [-0.005]", "measurement.noise_std"),
        ("k1 = [0.0, 0.0]", "k1 = [0.0, 0.0, 0.0]", "gains.k1"),
        ("tf = 10.0", "tf = -1.0", "cost.tf"),
        ("x0 = [4.0, 4.0]", "x0 = [4.0]", "cost.x0"),
        ("w = 50.0", "w = 50.0\nbogus = 1", "bogus"),
    ],
)
def test_a_bad_scenario_field_is_a_value_error_with_the_cli_message(cli, tmp_path, old, new, field):
    assert old in HOLONOMIC
    path = tmp_path / "bad.toml"
    path.write_text(HOLONOMIC.replace(old, new, 1))
    expected = cli_error(cli, "evaluate", "--scenario", str(path))
    assert field in expected
    for call in (lambda: obsloop.Scenario(str(path)), lambda: obsloop.evaluate(path)):
        with pytest.raises(ValueError) as e:
            call()
        assert str(e.value) == expected
    with pytest.raises(ValueError) as e:
        obsloop.Scenario.from_toml(path.read_text(), str(path))
    assert str(e.value) == expected


def test_flags_are_refused_as_the_cli_refuses_them(cli):
    expected = cli_error(cli, "evaluate", "--scenario", "holonomic", "--rate-hz", "0")
    with pytest.raises(ValueError) as e:
        obsloop.evaluate("holonomic", rate_hz=0.0)
    assert str(e.value) == expected and "--rate-hz" in expected
    expected = cli_error(cli, "optimise", "--scenario", "holonomic", "--max-iterations", "0")
    with pytest.raises(ValueError) as e:
        obsloop.optimise("holonomic", max_iterations=0)
    assert str(e.value) == expected and "--max-iterations" in expected
    expected = cli_error(cli, "evaluate", "--scenario", "no-such-scenario")
    with pytest.raises(ValueError) as e:
        obsloop.evaluate("no-such-scenario")
    assert str(e.value) == expected and "no-such-scenario" in expected


def test_bad_gains_name_the_gain():
    with pytest.raises(ValueError, match=r"^scenario: gains\.k2\[1\]"):
        obsloop.evaluate("holonomic", [[0, 0], [0, np.nan], [0, 0], [0, 0]])
    with pytest.raises(ValueError, match=r"^scenario: gains\.k1\[0\]: .* = -1 is outside"):
        obsloop.evaluate("holonomic", [[-1, 0], [0, 0], [0, 0], [0, 0]])
    with pytest.raises(ValueError, match=r"^gains: expected 4 rows"):
        obsloop.evaluate("holonomic", np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"^gains\.k4: missing"):
        obsloop.evaluate("holonomic", {"k1": [0, 0], "k2": [0, 0], "k3": [0, 0]})
    with pytest.raises(ValueError, match=r"^gains: unknown key `k5`"):
        obsloop.Scenario("holonomic").with_gains({"k5": [0, 0]})


def test_other_arguments_name_themselves():
    with pytest.raises(ValueError, match=r"^objective: unknown `bogus`"):
        obsloop.evaluate("holonomic", objective="bogus")
    with pytest.raises(ValueError, match=r"^method: unknown `newton`"):
        obsloop.optimise("holonomic", method="newton")
    with pytest.raises(ValueError, match=r"^type: "):
        obsloop.gram("holonomic", "c")
    with pytest.raises(ValueError, match=r"^x0: expected 2 values, got 3"):
        obsloop.simulate("holonomic", x0=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match=r"system\.q is not symmetric"):
        obsloop.lqr(np.zeros((2, 2)), np.eye(2), [[1.0, 0.5], [0.0, 1.0]], np.eye(2))
