"""`optimise` reaches the paper's optimum on holonomic, and its gains evaluate to its J."""

import numpy as np

import obsloop
from conftest import assert_bitwise, cli_json

# The holonomic optimum obsloop reaches (README, tests/optimiser.rs), J* = 29.8314 to 4 decimals.
J_STAR = 29.8314


def test_optimise_reaches_j_star_on_holonomic():
    r = obsloop.optimise("holonomic")
    assert r["j"] <= J_STAR, r["j"]
    assert r["j"] < r["j_lqr"]
    assert r["termination"] != "max_iterations" or r["projected_gradient"] < 1e-4
    k = np.vstack([r["k"][f"k{j}"] for j in (1, 2, 3, 4)])
    assert k.shape == (4, 2)
    # The optimised gains, evaluated, give the optimiser's J.
    ev = obsloop.evaluate("holonomic", k)
    assert abs(ev["j"] - r["j"]) <= 1e-9 * abs(r["j"])


def test_optimise_equals_the_cli_json_but_for_the_elapsed_time(cli):
    ref = cli_json(cli, "optimise", "--scenario", "holonomic", "--threads", "1")
    got = obsloop.optimise("holonomic", threads=1)
    for r in (ref, got):
        assert r.pop("elapsed_s") > 0.0
    assert_bitwise(got, ref)


def test_hessian_false_skips_the_check_as_the_cli_no_hessian_does(cli):
    ref = cli_json(cli, "optimise", "--scenario", "holonomic", "--threads", "1", "--no-hessian")
    got = obsloop.optimise("holonomic", threads=1, hessian=False)
    assert got["hessian_curvature"] == "unchecked", got["hessian_curvature"]
    assert got["hessian_min_eig"] is None and got["hessian_max_eig"] is None
    for r in (ref, got):
        assert r.pop("elapsed_s") > 0.0
    assert_bitwise(got, ref)
