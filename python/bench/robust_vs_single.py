"""Gains optimised for one x0 against gains optimised for a set of initial states, judged from
starts NOT in the set: λ_min of the Gramian W (the observability index) and the EKF's error.

    python python/bench/robust_vs_single.py --scenario holonomic \
        --set '{"kind": "box", "lo": [2, -4], "hi": [6, 6], "count": 12, "seed": 1}' \
        --test '{"kind": "box", "lo": [2, -4], "hi": [6, 6], "count": 24, "seed": 99}'

Prints one JSON object: for each design (LQR, one x0, the set) the gains, and over the test
starts λ_min(W) (min / median) and the EKF's error (RMS over the last 20 % of the run, and at
the end; median / worst over the test starts, averaged over --seeds noise seeds).
"""

from __future__ import annotations

import argparse
import json
import statistics

import numpy as np

import obsloop


def gains_of(r):
    return np.array([r["k"][g] for g in ("k1", "k2", "k3", "k4")])


def judge(sc, k, test, seeds):
    ev = obsloop.evaluate(sc, k, x0_set=test)
    s = ev["x0_set"]
    lam = s["per_start"]["min_eig"]
    starts = s["per_start"]["x0"]
    rms, final = [], []
    for x0 in starts:
        runs = [obsloop.simulate(sc, k, seed=seed, x0=list(x0))["summary"] for seed in seeds]
        rms.append(statistics.mean(r["estimate_error_rms_last20"] for r in runs))
        final.append(statistics.mean(r["estimate_error_final"] for r in runs))
    return {
        "lambda_min_W": {"min": float(np.min(lam)), "median": float(np.median(lam))},
        "ekf_rms_last20": {"median": statistics.median(rms), "worst": max(rms)},
        "ekf_final": {"median": statistics.median(final), "worst": max(final)},
        "j_on_test_set_mean": float(np.mean(s["per_start"]["j"])),
        "theorem1_violated_on_test_set": bool(s["theorem1_violated"]),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="holonomic")
    ap.add_argument("--set", required=True, help="x0_set of the robust design (JSON)")
    ap.add_argument("--aggregate", default="mean")
    ap.add_argument("--test", required=True, help="held-out starts (JSON x0_set)")
    ap.add_argument("--objective", default=None)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    sc = obsloop.Scenario(args.scenario)
    if args.objective:
        sc = sc.with_overrides({"cost": {"objective": args.objective}})
    train, test = json.loads(args.set), json.loads(args.test)
    seeds = list(range(1, args.seeds + 1))
    one = obsloop.optimise(sc)
    robust = obsloop.optimise(sc, x0_set=train, aggregate=args.aggregate)
    lqr = np.zeros((4, sc.p))
    train_states = sc.with_x0_set(train).x0_set
    test_states = sc.with_x0_set(test).x0_set
    overlap = {tuple(x) for x in train_states} & {tuple(x) for x in test_states}
    assert not overlap, "the test starts must not be in the set"
    out = {
        "scenario": sc.name,
        "set": train,
        "aggregate": args.aggregate,
        "test": test,
        "noise_seeds": seeds,
        "designs": {},
    }
    for name, k, r in [("lqr", lqr, None), ("one_x0", gains_of(one), one), ("set", gains_of(robust), robust)]:
        out["designs"][name] = {
            "gains": k.tolist(),
            "optimiser_j": None if r is None else r["j"],
            "held_out": judge(sc, k, test_states, seeds),
        }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
