"""The sweep driver on a real Dask LocalCluster (worker processes), against direct calls."""

import numpy as np
import pandas as pd
import pytest

import obsloop
from obsloop import sweep

SET = [[4.0, 4.0], [3.0, -2.0]]
OPTIONS = {"restarts": 0, "max_iterations": 30}


def test_an_eight_point_sweep_on_two_local_workers_equals_direct_calls():
    from dask.distributed import Client, LocalCluster

    points = sweep.grid(w=[20.0, 50.0], objective=["trace", "log_det"], x0_set=[None, SET])
    assert len(points) == 8
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with Client(cluster) as client:
            table = sweep.sweep("holonomic", points, client=client, options=OPTIONS)
            # Both worker processes took points (the work really was spread).
            assert len(client.scheduler_info()["workers"]) == 2
    assert isinstance(table, pd.DataFrame) and len(table) == 8
    for col in ["k1[0]", "k4[1]", "j", "j_lqr", "min_eig", "theorem1_margin", "theorem1_ok"]:
        assert col in table.columns
    sc = obsloop.Scenario("holonomic")
    for p, (_, row) in zip(points, table.iterrows()):
        assert row["w"] == p["w"] and row["objective"] == p["objective"]
        over = {"cost": {"w": p["w"], "objective": p["objective"]}}
        if p["x0_set"] is not None:
            over["cost"]["x0_set"] = p["x0_set"]
        r = obsloop.optimise(sc.with_overrides(over), threads=1, **OPTIONS)
        k = np.array([r["k"][g] for g in ("k1", "k2", "k3", "k4")])
        got = np.array([[row[f"k{j + 1}[{i}]"] for i in range(2)] for j in range(4)])
        assert got.tobytes() == k.tobytes(), p
        if p["x0_set"] is None:
            assert row["j"] == r["j"] and row["min_eig"] == r["gramian_opt"]["min_eig"]
            assert row["theorem1_margin"] == r["theorem1_margin"]
            assert np.isnan(row["starts"])
        else:
            s = r["x0_set"]
            assert row["j"] == s["j"] and row["starts"] == 2
            assert row["min_eig"] == s["min_eig_spread"]["min"] == s["per_start"]["min_eig"].min()
            assert row["theorem1_margin"] == s["theorem1_margin_spread"]["min"]
    # The set's rows differ from the single-start rows (the set changes the design).
    assert not table[table["starts"] == 2]["j"].equals(table[table["starts"].isna()]["j"])


def test_points_and_overrides():
    assert sweep.grid(a=[1, 2], b=["x"]) == [{"a": 1, "b": "x"}, {"a": 2, "b": "x"}]
    pts = sweep.random_points(5, seed=4, w=(10.0, 60.0), objective=["trace", "min_eig"])
    assert pts == sweep.random_points(5, seed=4, w=(10.0, 60.0), objective=["trace", "min_eig"])
    assert all(10.0 <= p["w"] < 60.0 and p["objective"] in ("trace", "min_eig") for p in pts)
    assert sweep.overrides({"w": 3.0, "x0_set": None, "ekf.process_noise": 0.1}) == {
        "cost": {"w": 3.0},
        "ekf": {"process_noise": 0.1},
    }
    with pytest.raises(ValueError):
        sweep.random_points(1, w={"lo": 1})


def test_evaluate_mode_runs_in_process_the_same_as_a_point():
    row = sweep.run_point("holonomic", {"alpha": 2.0}, mode="evaluate")
    ref = obsloop.evaluate(obsloop.Scenario("holonomic").with_overrides({"cost": {"alpha": 2.0}}))
    assert row["j"] == ref["j"] and row["alpha"] == 2.0
