"""`evaluate`, `gram` and `simulate` against the command's JSON, bit for bit."""

import numpy as np
import pytest

import obsloop
from conftest import ROOT, assert_bitwise, cli_json

CASES = [
    ("holonomic", []),
    ("consensus", []),
    ("auv-range", []),
    ("holonomic", ["--objective", "log_det"]),
    ("holonomic", ["--rate-hz", "50"]),
]


@pytest.mark.parametrize("name,flags", CASES)
def test_evaluate_equals_the_cli_json_bitwise(cli, name, flags):
    ref = cli_json(cli, "evaluate", "--scenario", name, *flags)
    kw = {}
    if "--objective" in flags:
        kw["objective"] = flags[flags.index("--objective") + 1]
    if "--rate-hz" in flags:
        kw["rate_hz"] = float(flags[flags.index("--rate-hz") + 1])
    got = obsloop.evaluate(name, **kw)
    assert_bitwise(got, ref)
    assert isinstance(got["gramian"]["matrix"], np.ndarray)
    assert got["gramian"]["matrix"].shape == (ref["n"], ref["n"])


def test_evaluate_of_a_scenario_file_and_object_and_other_gains(cli, tmp_path):
    path = ROOT / "scenarios" / "holonomic.toml"
    ref = cli_json(cli, "evaluate", "--scenario", str(path))
    assert_bitwise(obsloop.evaluate(path), ref)
    assert_bitwise(obsloop.evaluate(obsloop.Scenario(str(path))), ref)
    # Other gains: the same as a scenario file that has them as its [gains].
    gains = np.array([[0.5, 0.25], [0.0, 0.0], [0.1, 0.2], [0.0, 0.3]])
    text = path.read_text()
    other = tmp_path / "other.toml"
    start = text.index("[gains]")
    end = text.index("\n[", start + 1)
    rows = "\n".join(f"k{j + 1} = {[float(v) for v in gains[j]]}" for j in range(4))
    other.write_text(text[:start] + "[gains]\n" + rows + "\n" + text[end:])
    ref_other = cli_json(cli, "evaluate", "--scenario", str(other))
    assert ref_other["j"] != ref["j"]
    assert_bitwise(obsloop.evaluate("holonomic", gains), ref_other)
    as_dict = {f"k{j + 1}": gains[j] for j in range(4)}
    assert_bitwise(obsloop.evaluate("holonomic", as_dict), ref_other)
    assert_bitwise(obsloop.evaluate(obsloop.Scenario("holonomic").with_gains(gains)), ref_other)


def test_gram_is_evaluates_gramian_matrix():
    w = obsloop.gram("holonomic")
    ev = obsloop.evaluate("holonomic")
    assert w.tobytes() == ev["gramian"]["matrix"].tobytes()
    assert np.allclose(w, w.T)
    assert np.linalg.eigvalsh(w).min() == pytest.approx(ev["gramian"]["min_eig"], rel=1e-9)


def test_simulate_summary_equals_the_cli_and_series_are_arrays(cli):
    ref = cli_json(cli, "simulate", "--scenario", "holonomic", "--seed", "7", "--estimate")
    run = obsloop.simulate("holonomic", seed=7, estimate=True)
    assert_bitwise(run["summary"], ref)
    k = ref["samples"]
    sc = obsloop.Scenario("holonomic")
    assert run["t"].shape[0] == run["x"].shape[0] == run["x_hat"].shape[0]
    assert run["x"].shape[1] == sc.n and run["u"].shape[1] == sc.p and run["y"].shape[1] == sc.m
    assert run["t"].shape[0] in (k, k + 1)
    assert run["x"][0].tobytes() == sc.x0.tobytes()
    assert run["x"][-1].tobytes() == np.asarray(ref["state_final"]).tobytes()
    assert run["y_valid"].dtype == np.bool_


def test_a_scenario_pickles_with_its_gains():
    # Process pools (and the sweeps built on them) send scenarios to other processes.
    import pickle

    gains = np.array([[0.5, 0.25], [0.0, 0.0], [0.1, 0.2], [0.0, 0.3]])
    sc = obsloop.Scenario("holonomic").with_gains(gains)
    back = pickle.loads(pickle.dumps(sc))
    assert repr(back) == repr(sc)
    assert back.gains.tobytes() == gains.tobytes()
    assert_bitwise(obsloop.evaluate(back), obsloop.evaluate(sc))
