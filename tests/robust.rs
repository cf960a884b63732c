//! Gains robust over a set of initial states (`src/robust.rs`): the aggregate's gradient
//! against sixth-order central differences of the aggregate of independently integrated `J_i`
//! (`cost::CostEvaluator`), for the mean, the smooth maximum and the CVaR; a one-state set is
//! the plain `J` bit for bit; the thread count changes nothing; the set's synthesis; and the
//! validation of `[cost] x0_set`, `[cost] aggregate` and `--x0-set`.

use std::process::Command;

use nalgebra::{Const, SVector};
use obsloop::cost::{CostEvaluator, CostWeights};
use obsloop::gains::{Gains, arrays, rows};
use obsloop::ode::Tolerances;
use obsloop::robust::{Aggregate, MAX_TEMPERATURE, RobustSet, sample_ball, sample_box};
use obsloop::scenario::{Scenario, SizedScenario};
use obsloop::sensitivity::scenario_sensitivity;

type Holonomic = SizedScenario<Const<2>, Const<2>, Const<1>>;

fn holonomic() -> Holonomic {
    SizedScenario::fixed(&Scenario::load("holonomic").unwrap()).unwrap()
}

/// A set whose costs are well apart at [`K`] (so the max and the CVaR tail keep their order
/// under the difference stencil).
fn set() -> Vec<SVector<f64, 2>> {
    [[4.0, 4.0], [3.0, -2.0], [-2.5, 4.5], [5.0, 1.0]]
        .map(SVector::from)
        .to_vec()
}

/// Gains inside the valid set, away from its bounds, inputs not alike.
const K: [[f64; 2]; 4] = [[0.6, 0.3], [1.4, 2.2], [0.7, -1.1], [0.5, 0.9]];

const AGGREGATES: [&str; 5] = ["mean", "max", "max:2.5", "cvar:0.6", "cvar:0.3"];

/// `J_X` of gains `k`: each `J_i` by the plain cost integration at tight tolerances.
fn j_set(s: &Holonomic, a: Aggregate, k: &[[f64; 2]; 4]) -> f64 {
    let j: Vec<f64> = set()
        .into_iter()
        .map(|x0| {
            let mut ev = CostEvaluator::new(&s.lqr, &s.model, CostWeights::from(&s.cost), x0);
            ev.tol = Tolerances::TIGHT;
            ev.evaluate_observed(&rows(*k), |_, _| {}).unwrap().j
        })
        .collect();
    a.combine(&j).0
}

/// Sixth-order central differences of [`j_set`], step `h`.
fn fd(s: &Holonomic, a: Aggregate, k: &[[f64; 2]; 4], h: f64) -> [[f64; 2]; 4] {
    let mut out = [[0.0; 2]; 4];
    for j in 0..4 {
        for i in 0..2 {
            let f = |m: f64| {
                let mut kk = *k;
                kk[j][i] += m * h;
                j_set(s, a, &kk)
            };
            let d = 45.0 * (f(1.0) - f(-1.0)) - 9.0 * (f(2.0) - f(-2.0)) + (f(3.0) - f(-3.0));
            out[j][i] = d / (60.0 * h);
        }
    }
    out
}

#[test]
fn the_aggregate_gradient_matches_central_differences() {
    let s = holonomic();
    let mut template = scenario_sensitivity(&s);
    template.tol = Tolerances::TIGHT;
    for name in AGGREGATES {
        let a: Aggregate = name.parse().unwrap();
        let r = RobustSet::new(set(), a, 2)
            .gradient(&template, &rows(K))
            .unwrap();
        let ad = arrays(&r.total.dj_dk);
        let fd = fd(&s, a, &K, 2e-3);
        let scale = fd.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
        let worst = ad
            .iter()
            .flatten()
            .zip(fd.iter().flatten())
            .map(|(a, f)| (a - f).abs() / f.abs().max(1e-3 * scale))
            .fold(0.0f64, f64::max);
        eprintln!(
            "{name}: J_i {:?} weights {:?}\n  ad {ad:?}\n  fd {fd:?}\n  worst {worst:.2e}",
            r.per_start
                .iter()
                .map(|g| g.evaluation.j)
                .collect::<Vec<_>>(),
            r.weights
        );
        assert!(worst <= 1e-6, "{name}: relative error {worst:e}");
        // The value is the aggregate of the plain integrations too.
        let j = j_set(&s, a, &K);
        assert!(
            (r.total.evaluation.j - j).abs() <= 1e-9 * j.abs(),
            "{name}: {} vs {j}",
            r.total.evaluation.j
        );
    }
}

#[test]
fn the_aggregates_weigh_as_documented() {
    let j = [3.0, 10.0, 7.0, 1.0];
    let (mean, w) = Aggregate::Mean.combine(&j);
    assert_eq!((mean, w), (5.25, vec![0.25; 4]));
    // The smooth maximum lies in [max, max + τ ln N] and tends to the maximum as τ falls.
    for tau in [MAX_TEMPERATURE, 0.5, 3.0] {
        let (m, w) = Aggregate::Max { temperature: tau }.combine(&j);
        assert!(m >= 10.0 && m <= 10.0 + tau * 4f64.ln(), "τ {tau}: {m}");
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        assert!(w[1] > w[2] && w[2] > w[0] && w[0] > w[3]);
    }
    // CVaR at β = 0.5 of four: the mean of the worst two; at 0.6 the worst and 0.6 of the next.
    let (c, w) = Aggregate::Cvar { beta: 0.5 }.combine(&j);
    assert_eq!(c, 8.5);
    assert_eq!(w, vec![0.0, 0.5, 0.5, 0.0]);
    let (c, w) = Aggregate::Cvar { beta: 0.6 }.combine(&j);
    assert!((c - (10.0 + 0.6 * 7.0) / 1.6).abs() < 1e-12, "{c}");
    assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-15);
    // Rockafellar–Uryasev: min_t t + Σ(J_i − t)₊/((1 − β)N) is attained at t = the VaR.
    let ru = |t: f64| t + j.iter().map(|v| (v - t).max(0.0)).sum::<f64>() / (0.4 * 4.0);
    assert!((ru(7.0) - c).abs() < 1e-12);
    for t in [0.0, 5.0, 6.9, 7.1, 9.0, 12.0] {
        assert!(ru(t) >= c - 1e-12, "t {t}: {} < {c}", ru(t));
    }
}

#[test]
fn a_one_state_set_is_the_plain_cost_bit_for_bit() {
    let s = holonomic();
    let template = scenario_sensitivity(&s);
    let plain = scenario_sensitivity(&s).evaluate_raw(&rows(K)).unwrap();
    for name in AGGREGATES {
        let a: Aggregate = name.parse().unwrap();
        let r = RobustSet::new(vec![s.x0], a, 2)
            .gradient(&template, &rows(K))
            .unwrap();
        assert_eq!(r.total.evaluation.j.to_bits(), plain.evaluation.j.to_bits());
        for (a, b) in arrays(&r.total.dj_dk)
            .iter()
            .flatten()
            .zip(arrays(&plain.dj_dk).iter().flatten())
        {
            assert_eq!(a.to_bits(), b.to_bits(), "{name}");
        }
        assert_eq!(r.total.evaluation.gramian, plain.evaluation.gramian);
        assert_eq!(
            r.total.evaluation.theorem1_margin,
            plain.evaluation.theorem1_margin
        );
    }
    // And through the scenario's own table, on the command's path.
    let text = obsloop::scenario::source_text("holonomic")
        .unwrap()
        .replace(
            "w = 50.0",
            "w = 50.0\nx0_set = [[4.0, 4.0]]\naggregate = \"cvar:0.9\"",
        );
    let sc = Scenario::from_toml(&text, "one").unwrap();
    let v = obsloop::report::evaluate(&sc, None, 100.0).unwrap();
    let plain =
        obsloop::report::evaluate(&Scenario::load("holonomic").unwrap(), None, 100.0).unwrap();
    let set = &v["x0_set"];
    assert_eq!(set["count"], 1);
    assert_eq!(set["aggregate"], "cvar:0.9");
    assert_eq!(set["j"], set["per_start"]["j"][0]);
    assert_eq!(set["gradient"], plain["gradient"]);
}

#[test]
fn the_thread_count_changes_nothing() {
    let s = holonomic();
    let template = scenario_sensitivity(&s);
    let states: Vec<SVector<f64, 2>> = sample_box(&[-5.0, -5.0], &[5.0, 5.0], 7, 3)
        .into_iter()
        .map(|x| SVector::from_column_slice(&x))
        .collect();
    for name in ["mean", "max", "cvar:0.75"] {
        let a: Aggregate = name.parse().unwrap();
        let one = RobustSet::new(states.clone(), a, 1)
            .gradient(&template, &rows(K))
            .unwrap();
        for threads in [2, 3, 16] {
            let many = RobustSet::new(states.clone(), a, threads)
                .gradient(&template, &rows(K))
                .unwrap();
            assert_eq!(
                many.total.evaluation, one.total.evaluation,
                "{name} {threads}"
            );
            assert_eq!(many.total.dj_dk, one.total.dj_dk, "{name} {threads}");
            assert_eq!(many.weights, one.weights);
        }
    }
}

#[test]
fn sampled_sets_lie_in_their_box_and_ball_and_follow_their_seed() {
    let b = sample_box(&[1.0, -2.0, 0.0], &[2.0, 2.0, 0.0], 200, 9);
    assert_eq!(b.len(), 200);
    for x in &b {
        assert!((1.0..2.0).contains(&x[0]) && (-2.0..2.0).contains(&x[1]) && x[2] == 0.0);
    }
    assert_eq!(b, sample_box(&[1.0, -2.0, 0.0], &[2.0, 2.0, 0.0], 200, 9));
    assert_ne!(b, sample_box(&[1.0, -2.0, 0.0], &[2.0, 2.0, 0.0], 200, 10));
    let c = [4.0, 4.0];
    let ball = sample_ball(&c, 0.5, 400, 1);
    let r = |x: &Vec<f64>| ((x[0] - c[0]).powi(2) + (x[1] - c[1]).powi(2)).sqrt();
    assert!(ball.iter().all(|x| r(x) <= 0.5 + 1e-12));
    // Uniform in the disc: a quarter of the samples within half the radius (±4σ of 400 draws).
    let inner = ball.iter().filter(|x| r(x) <= 0.25).count();
    assert!((60..=140).contains(&inner), "{inner} of 400 within r/2");
    // Every quadrant around the centre is visited.
    for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
        assert!(
            ball.iter()
                .any(|x| (x[0] - c[0]) * sx > 0.0 && (x[1] - c[1]) * sy > 0.0)
        );
    }
}

#[test]
fn gains_optimised_for_the_set_do_better_on_it_than_gains_for_one_state() {
    let base = obsloop::scenario::source_text("holonomic").unwrap();
    let with_set = base.replace(
        "w = 50.0",
        "w = 50.0\nx0_set = { kind = \"ball\", radius = 2.0, count = 6, seed = 5 }\naggregate = \"mean\"",
    );
    let robust_sc = Scenario::from_toml(&with_set, "set").unwrap();
    let mut req = obsloop::report::OptimiseRequest::at_rate(100.0);
    req.restarts = Some(1);
    let (set_v, set_gains) = obsloop::report::optimise(&robust_sc, &req, &mut |_| {}).unwrap();
    let (_, one_gains) =
        obsloop::report::optimise(&Scenario::load("holonomic").unwrap(), &req, &mut |_| {})
            .unwrap();
    // The optimiser's J is the set's aggregate, and the report's block says the same.
    assert_eq!(set_v["j"], set_v["x0_set"]["j"]);
    assert_eq!(set_v["x0_set"]["count"], 6);
    let eval = |g: &obsloop::gains::GainsTable| {
        let mut sc = robust_sc.clone();
        sc.gains = g.clone();
        obsloop::report::evaluate(&sc, None, 100.0).unwrap()["x0_set"]["j"]
            .as_f64()
            .unwrap()
    };
    let (j_set, j_one) = (eval(&set_gains), eval(&one_gains));
    eprintln!("aggregate J over the set: set gains {j_set}, one-state gains {j_one}");
    assert!(j_set < j_one, "{j_set} !< {j_one}");
    let _ = Gains::lqr(Const::<2>);
}

// ---------------------------------------------------------------------------------------------
// Validation.

fn load_with(cost_lines: &str) -> Result<Scenario, String> {
    let text = obsloop::scenario::source_text("holonomic")
        .unwrap()
        .replace("w = 50.0", &format!("w = 50.0\n{cost_lines}"));
    Scenario::from_toml(&text, "case").map_err(|e| e.to_string())
}

#[test]
fn a_valid_set_loads_in_each_form() {
    let sc = load_with("x0_set = [[4.0, 4.0], [1.0, -3.0]]\naggregate = \"max\"").unwrap();
    assert_eq!(sc.cost.x0_set, Some(vec![vec![4.0, 4.0], vec![1.0, -3.0]]));
    assert_eq!(
        sc.cost.aggregate,
        Aggregate::Max {
            temperature: MAX_TEMPERATURE
        }
    );
    let sc =
        load_with("x0_set = { kind = \"box\", lo = [1, 1], hi = [2, 3], count = 5, seed = 2 }")
            .unwrap();
    assert_eq!(
        sc.cost.x0_set,
        Some(sample_box(&[1.0, 1.0], &[2.0, 3.0], 5, 2))
    );
    assert_eq!(sc.cost.aggregate, Aggregate::Mean);
    let sc = load_with(
        "x0_set = { kind = \"ball\", radius = 0.5, count = 3 }\naggregate = \"cvar:0.9\"",
    )
    .unwrap();
    assert_eq!(sc.cost.x0_set, Some(sample_ball(&[4.0, 4.0], 0.5, 3, 0)));
    assert_eq!(sc.cost.aggregate, Aggregate::Cvar { beta: 0.9 });
    assert_eq!(sc.cost.aggregate.to_string(), "cvar:0.9");
}

#[test]
fn bad_sets_and_aggregates_are_refused_naming_the_field() {
    let cases = [
        (
            "x0_set = [[4.0, 4.0], [1.0]]",
            "cost.x0_set[1]: expected 2 values, got 1",
        ),
        (
            "x0_set = [[4.0, nan]]",
            "cost.x0_set[0][1]: NaN is not finite",
        ),
        (
            "x0_set = [[4.0, inf]]",
            "cost.x0_set[0][1]: inf is not finite",
        ),
        (
            "x0_set = [[0.0, 0.0]]",
            "cost.x0_set[0]: must not be the origin",
        ),
        ("x0_set = []", "cost.x0_set: needs at least one state"),
        ("x0_set = 3", "cost.x0_set: expected a list of states"),
        (
            "x0_set = { kind = \"box\", lo = [1, 1], hi = [2, 2], count = 0 }",
            "cost.x0_set.count: must be in [1, 10000], got 0",
        ),
        (
            "x0_set = { kind = \"box\", lo = [1, 1], hi = [2, 2], count = -3 }",
            "cost.x0_set.count: must be in [1, 10000], got -3",
        ),
        (
            "x0_set = { kind = \"box\", lo = [1, 1], hi = [2, 2] }",
            "cost.x0_set.count: missing",
        ),
        (
            "x0_set = { kind = \"box\", lo = [3, 1], hi = [2, 2], count = 2 }",
            "cost.x0_set.lo[0]: 3 exceeds hi[0] = 2",
        ),
        (
            "x0_set = { kind = \"box\", lo = [1, 1, 1], hi = [2, 2], count = 2 }",
            "cost.x0_set.lo: expected 2 values, got 3",
        ),
        (
            "x0_set = { kind = \"box\", hi = [2, 2], count = 2 }",
            "cost.x0_set.lo: missing",
        ),
        (
            "x0_set = { kind = \"box\", lo = [1, 1], hi = [2, 2], radius = 1.0, count = 2 }",
            "cost.x0_set.radius: not a field of kind = \"box\"",
        ),
        (
            "x0_set = { kind = \"ball\", radius = 0.0, count = 2 }",
            "cost.x0_set.radius: must be a finite number > 0, got 0",
        ),
        (
            "x0_set = { kind = \"ball\", count = 2 }",
            "cost.x0_set.radius: missing",
        ),
        (
            "x0_set = { kind = \"ball\", center = [1, inf], radius = 1.0, count = 2 }",
            "cost.x0_set.center[1]: inf is not finite",
        ),
        (
            "x0_set = { kind = \"cube\", count = 2 }",
            "cost.x0_set.kind: unknown kind `cube`",
        ),
        (
            "aggregate = \"mean\"",
            "cost.aggregate: only used with cost.x0_set",
        ),
        (
            "x0_set = [[4.0, 4.0]]\naggregate = \"median\"",
            "cost.aggregate: unknown aggregate `median`",
        ),
        (
            "x0_set = [[4.0, 4.0]]\naggregate = \"cvar:1.5\"",
            "cost.aggregate: cvar: the level must lie in (0, 1)",
        ),
        (
            "x0_set = [[4.0, 4.0]]\naggregate = \"cvar:0\"",
            "cost.aggregate: cvar: the level must lie in (0, 1)",
        ),
        (
            "x0_set = [[4.0, 4.0]]\naggregate = \"cvar:high\"",
            "cost.aggregate: cvar: `high` is not a number",
        ),
        (
            "x0_set = [[4.0, 4.0]]\naggregate = \"max:-1\"",
            "cost.aggregate: max: the temperature must be a finite number > 0, got -1",
        ),
    ];
    for (lines, expected) in cases {
        let e = load_with(lines).unwrap_err();
        assert!(
            e.contains(expected),
            "{lines}:\n  got {e}\n  want {expected}"
        );
    }
}

fn obsloop(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_obsloop"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn the_x0_set_flag_reports_the_spread_and_refuses_bad_files() {
    let dir = std::env::temp_dir().join(format!("obsloop-robust-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = dir.join("set.toml");
    std::fs::write(
        &good,
        "x0_set = [[4.0, 4.0], [3.0, -2.0], [-2.5, 4.5]]\naggregate = \"cvar:0.5\"\n",
    )
    .unwrap();
    let good = good.to_str().unwrap();
    let out = obsloop(&[
        "evaluate",
        "--scenario",
        "holonomic",
        "--x0-set",
        good,
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let set = &v["x0_set"];
    assert_eq!(set["count"], 3);
    assert_eq!(set["aggregate"], "cvar:0.5");
    let j: Vec<f64> = set["per_start"]["j"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let lam = set["per_start"]["min_eig"].as_array().unwrap();
    assert_eq!(lam.len(), 3);
    let spread = &set["j_spread"];
    assert_eq!(
        spread["min"].as_f64().unwrap(),
        j.iter().copied().fold(f64::INFINITY, f64::min)
    );
    assert_eq!(
        spread["max"].as_f64().unwrap(),
        j.iter().copied().fold(f64::NEG_INFINITY, f64::max)
    );
    let expect = Aggregate::Cvar { beta: 0.5 }.combine(&j).0;
    assert_eq!(set["j"].as_f64().unwrap(), expect);
    // The flag overrides the file's aggregate; the table prints the per-start rows.
    let out = obsloop(&["evaluate", "--x0-set", good, "--aggregate", "max"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("x0 set: 3 states, aggregate max"), "{text}");
    assert_eq!(text.matches("\n      2  [").count(), 1, "{text}");

    let bad = dir.join("bad.toml");
    for (body, expected) in [
        (
            "x0_set = [[4.0, 4.0, 1.0]]\n",
            "x0_set[0]: expected 2 values, got 3",
        ),
        (
            "x0_set = [[4.0, 4.0]]\nextra = 1\n",
            "unknown field `extra`",
        ),
        (
            "x0_set = [[4.0, 4.0]]\naggregate = \"cvar:2\"\n",
            "aggregate: cvar: the level",
        ),
        ("aggregate = \"mean\"\n", "missing field `x0_set`"),
    ] {
        std::fs::write(&bad, body).unwrap();
        let out = obsloop(&["evaluate", "--x0-set", bad.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{body}: {err}");
        assert!(
            err.contains("--x0-set") && err.contains(expected),
            "{body}: {err}"
        );
    }
    let out = obsloop(&["optimise", "--aggregate", "max"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--aggregate: only used with"));
    let _ = std::fs::remove_dir_all(&dir);
}
