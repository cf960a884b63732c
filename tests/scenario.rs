//! Scenario files: the built-ins load, and every kind of bad input is refused with the field at
//! fault named. A fuzz-style property test mutates valid files: the parser never panics.

use proptest::prelude::*;

use obsloop::scenario::{BUILTIN, Scenario, ScenarioError, WaitStrategy};

const HOLONOMIC: &str = BUILTIN[0].1;

fn err(text: &str) -> String {
    Scenario::from_toml(text, "test.toml")
        .unwrap_err()
        .to_string()
}

#[test]
fn builtins_load_with_the_papers_values() {
    let h = Scenario::load("holonomic").unwrap();
    assert_eq!((h.n(), h.p(), h.m()), (2, 2, 1));
    assert_eq!(h.cost.x0, vec![4.0, 4.0]);
    assert_eq!((h.cost.alpha, h.cost.w), (3.0, 50.0));
    assert_eq!(h.ekf.sample_period, 0.05);
    assert_eq!(h.ekf.x_hat0_scale, 1.25);
    assert_eq!(h.optimiser.start.k1, vec![0.5, 0.1]);
    assert_eq!(h.optimiser.bounds[3], [0.0, std::f64::consts::FRAC_PI_2]);
    let c = Scenario::load("consensus").unwrap();
    assert_eq!((c.n(), c.p(), c.m()), (3, 1, 2));
    assert_eq!(c.cost.x0, vec![1.0, 2.0, 3.0]);
    assert_eq!((c.cost.alpha, c.cost.w), (3.0, 1.0));
}

#[test]
fn unknown_names_are_refused() {
    assert!(matches!(
        Scenario::load("nope"),
        Err(ScenarioError::Unknown(_))
    ));
    let e = err(&HOLONOMIC.replace("eps = 0.01", "eps = 0.01\nepsilon = 2.0"));
    assert!(e.contains("epsilon"), "{e}");
    let e = err(&HOLONOMIC.replace("[cost]", "[costs]"));
    assert!(e.contains("costs"), "{e}");
}

#[test]
fn shapes_and_values_name_their_field() {
    let cases = [
        (
            HOLONOMIC.replace("b = [[1.0, 0.0], [0.0, 1.0]]", "b = [[1.0, 0.0]]"),
            "system.b",
        ),
        (
            HOLONOMIC.replace("a = [[0.0, 0.0], [0.0, 0.0]]", "a = [[0.0, 0.0], [0.0]]"),
            "system.a",
        ),
        (
            HOLONOMIC.replace(
                "q = [[1.0, 0.0], [0.0, 1.0]]",
                "q = [[1.0, 0.0], [0.0, -1.0]]",
            ),
            "system.q",
        ),
        (
            HOLONOMIC.replace(
                "r = [[1.0, 0.0], [0.0, 1.0]]",
                "r = [[1.0, 2.0], [2.0, 1.0]]",
            ),
            "system.r",
        ),
        (
            HOLONOMIC.replace("num = [1]", "num = [7]"),
            "measurement.num[0]",
        ),
        (
            HOLONOMIC.replace("kind = \"ratio\"", "kind = \"sonar\""),
            "measurement.kind",
        ),
        (
            HOLONOMIC.replace("noise_std = [0.005]", "noise_std = [-1.0]"),
            "measurement.noise_std[0]",
        ),
        (
            HOLONOMIC.replace("k1 = [0.0, 0.0]", "k1 = [0.0, -1.0]"),
            "gains.k1[1]",
        ),
        (
            HOLONOMIC.replace("k4 = [0.0, 0.0]", "k4 = [0.0, 2.0]"),
            "gains.k4[1]",
        ),
        (
            HOLONOMIC.replace("k2 = [0.0, 0.0]", "k2 = [0.0]"),
            "gains.k2",
        ),
        (
            HOLONOMIC.replace("x0 = [4.0, 4.0]", "x0 = [4.0]"),
            "cost.x0",
        ),
        (HOLONOMIC.replace("eps = 0.01", "eps = 0.0"), "cost.eps"),
        (HOLONOMIC.replace("tf = 10.0", "tf = -1.0"), "cost.tf"),
        (
            format!("{HOLONOMIC}\n[runtime]\nrate_hz = 0.0\n"),
            "runtime.rate_hz",
        ),
        (
            format!("{HOLONOMIC}\n[runtime]\nrate_hz = 1e9\n"),
            "runtime.rate_hz",
        ),
        (
            format!("{HOLONOMIC}\n[runtime]\nwait = \"nap\"\n"),
            "runtime.wait",
        ),
        (
            format!("{HOLONOMIC}\n[ekf]\np0 = [[1.0, 0.0], [0.0, -1.0]]\n"),
            "ekf.p0",
        ),
        (
            HOLONOMIC.replace("start = { k1 = [0.5, 0.1]", "start = { k1 = [-0.5, 0.1]"),
            "optimiser.start.k1[0]",
        ),
    ];
    for (text, field) in cases {
        let e = err(&text);
        assert!(e.contains(field), "expected `{field}` in: {e}");
    }
}

#[test]
fn non_stabilisable_system_is_refused() {
    // x1' = x1 with no input on x1: unstable and uncontrollable.
    let text = HOLONOMIC
        .replace(
            "a = [[0.0, 0.0], [0.0, 0.0]]",
            "a = [[1.0, 0.0], [0.0, 0.0]]",
        )
        .replace("b = [[1.0, 0.0], [0.0, 1.0]]", "b = [[0.0], [1.0]]")
        .replace("r = [[1.0, 0.0], [0.0, 1.0]]", "r = [[1.0]]")
        .replace("k1 = [0.0, 0.0]", "k1 = [0.0]")
        .replace("k2 = [0.0, 0.0]", "k2 = [0.0]")
        .replace("k3 = [0.0, 0.0]", "k3 = [0.0]")
        .replace("k4 = [0.0, 0.0]", "k4 = [0.0]")
        .replace(
            "start = { k1 = [0.5, 0.1], k2 = [1.0, 1.0], k3 = [1.0, 1.0], k4 = [0.5, 0.5] }",
            "",
        );
    let e = err(&text);
    assert!(e.contains("stabilis"), "{e}");
}

#[test]
fn other_measurement_kinds_load() {
    let base = HOLONOMIC.replace("num = [1]\nden = [0]\n", "");
    let range = base
        .replace(
            "kind = \"ratio\"",
            "kind = \"range\"\nbeacons = [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]]",
        )
        .replace("noise_std = [0.005]", "noise_std = [0.01, 0.01, 0.01]");
    assert_eq!(Scenario::from_toml(&range, "lbl").unwrap().m(), 3);
    let bearing = base.replace(
        "kind = \"ratio\"",
        "kind = \"bearing\"\nbeacons = [[-1.0, 0.0]]",
    );
    assert_eq!(Scenario::from_toml(&bearing, "b").unwrap().m(), 1);
    let linear = base.replace("kind = \"ratio\"", "kind = \"linear\"\nc = [[1.0, 0.0]]");
    assert_eq!(Scenario::from_toml(&linear, "c").unwrap().m(), 1);
    let wrong = base.replace(
        "kind = \"ratio\"",
        "kind = \"range\"\nbeacons = [[0.0, 0.0], [1.0, 1.0]]",
    );
    assert!(err(&wrong).contains("measurement.beacons"));
}

/// Byte-level mutations of a valid file: the parser returns a scenario or an error, never panics.
fn mutate(text: &str, ops: &[(usize, u8, u8)]) -> String {
    let mut bytes = text.as_bytes().to_vec();
    let alphabet = b"0123456789.-+e[],=\"{} \nabkxrqnumdeintf_";
    for &(pos, op, ch) in ops {
        if bytes.is_empty() {
            break;
        }
        let i = pos % bytes.len();
        let c = alphabet[ch as usize % alphabet.len()];
        match op % 3 {
            0 => bytes[i] = c,
            1 => {
                bytes.remove(i);
            }
            _ => bytes.insert(i, c),
        }
    }
    String::from_utf8_lossy(&bytes).into_owned()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]
    #[test]
    fn mutated_files_never_panic(ops in prop::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 1..6), which in 0usize..2) {
        let text = mutate(BUILTIN[which].1, &ops);
        match Scenario::from_toml(&text, "fuzz.toml") {
            Ok(s) => prop_assert!(s.n() >= 1 && s.cost.tf > 0.0),
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
    }
}

#[test]
fn each_measurement_kind_takes_only_its_fields() {
    let cases = [
        (
            HOLONOMIC.replace("den = [0]", "den = [0]\nc = [[1.0, 0.0]]"),
            "unknown field `c`",
        ),
        (
            HOLONOMIC.replace("kind = \"ratio\"", "kind = \"linear\"\nc = [[1.0, 0.0]]"),
            "expected `c` or `noise_std`",
        ),
        (HOLONOMIC.replace("den = [0]\n", ""), "missing field `den`"),
        (
            HOLONOMIC.replace("kind = \"ratio\"\n", ""),
            "missing field `kind`",
        ),
        (
            HOLONOMIC.replace("kind = \"ratio\"", "kind = \"sonar\""),
            "ratio, bearing, range or linear",
        ),
    ];
    for (text, part) in cases {
        let e = err(&text);
        assert!(e.contains(part), "expected `{part}` in: {e}");
    }
}

#[test]
fn wait_strategy_reads_by_name() {
    let spin = format!("{HOLONOMIC}\n[runtime]\nwait = \"spin\"\n");
    let sc = Scenario::from_toml(&spin, "w").unwrap();
    assert_eq!(sc.runtime.wait, WaitStrategy::Spin);
    let h = Scenario::load("holonomic").unwrap();
    assert_eq!(h.runtime.wait, WaitStrategy::Hybrid);
    let e = err(&format!("{HOLONOMIC}\n[runtime]\nwait = \"nap\"\n"));
    assert!(e.contains("`event`, `spin`, `hybrid`"), "{e}");
}

#[test]
fn external_roles_are_loop_stages_named_once() {
    use obsloop::process::Process;
    let ok = format!("{HOLONOMIC}\n[runtime]\nexternal = [\"plant\", \"sensor\"]\n");
    let sc = Scenario::from_toml(&ok, "x").unwrap();
    assert_eq!(sc.runtime.external, vec![Process::Plant, Process::Sensor]);
    assert!(
        Scenario::load("holonomic")
            .unwrap()
            .runtime
            .external
            .is_empty()
    );
    for (list, says) in [
        ("[\"optimiser\"]", "not a loop stage"),
        ("[\"plant\", \"plant\"]", "listed twice"),
        ("[\"pump\"]", "unknown process `pump`"),
    ] {
        let e = err(&format!("{HOLONOMIC}\n[runtime]\nexternal = {list}\n"));
        assert!(e.contains("runtime.external["), "{e}");
        assert!(e.contains(says), "{e}");
    }
}

/// `[optimiser]` of holonomic with `extra` lines added.
fn with_optimiser(extra: &str) -> String {
    HOLONOMIC.replace("start = { k1", &format!("{extra}\nstart = {{ k1"))
}

/// [`with_optimiser`] with `cost.objective` written out, as receding mode needs.
fn with_receding(extra: &str) -> String {
    with_optimiser(extra).replace("w = 50.0", "w = 50.0\nobjective = \"trace\"")
}

#[test]
fn optimiser_mode_defaults_to_once_and_receding_takes_its_defaults() {
    use obsloop::scenario::{OptimiserMode, Receding};
    let load = |t: &str| Scenario::from_toml(t, "test.toml").unwrap().optimiser.mode;
    assert_eq!(load(HOLONOMIC), OptimiserMode::Once);
    assert_eq!(
        load(&with_optimiser("mode = \"once\"")),
        OptimiserMode::Once
    );
    assert_eq!(
        load(&with_receding("mode = \"receding\"")),
        OptimiserMode::Receding(Receding {
            horizon: 10.0, // cost.tf
            ..Receding::DEFAULT
        })
    );
    assert_eq!(
        load(&with_receding(
            "mode = \"receding\"\nreplan_period = 0.25\nhorizon = 2.0\nmargin = 0.0\n\
             stop_sigmas = 1.5\nstop_index = 1e4"
        )),
        OptimiserMode::Receding(Receding {
            replan_period: 0.25,
            horizon: 2.0,
            margin: 0.0,
            stop_sigmas: 1.5,
            stop_index: 1e4,
        })
    );
}

#[test]
fn bad_optimiser_mode_settings_name_their_field() {
    let rec = |line: &str| with_receding(&format!("mode = \"receding\"\n{line}"));
    let cases = [
        (with_optimiser("mode = \"sometimes\""), "optimiser.mode"),
        (with_optimiser("mode = 3"), "optimiser.mode"),
        (rec("replan_period = 0.0"), "optimiser.replan_period"),
        (rec("replan_period = -1.0"), "optimiser.replan_period"),
        (rec("replan_period = nan"), "optimiser.replan_period"),
        (rec("replan_period = \"1 s\""), "replan_period"),
        (rec("horizon = 0.0"), "optimiser.horizon"),
        (rec("horizon = inf"), "optimiser.horizon"),
        (rec("margin = -0.1"), "optimiser.margin"),
        (rec("margin = 1.0"), "optimiser.margin"),
        (rec("horizons = 2.0"), "horizons"),
        (rec("stop_sigmas = -1.0"), "optimiser.stop_sigmas"),
        (rec("stop_sigmas = inf"), "optimiser.stop_sigmas"),
        (rec("stop_index = 0.0"), "optimiser.stop_index"),
        (rec("stop_index = nan"), "optimiser.stop_index"),
        // The trace objective in receding mode only when asked for by name.
        (with_optimiser("mode = \"receding\""), "cost.objective"),
        (with_optimiser("stop_index = 1.0"), "optimiser.stop_index"),
        // Receding settings under mode = "once" would be silently unused.
        (
            with_optimiser("replan_period = 0.5"),
            "optimiser.replan_period",
        ),
        (
            with_optimiser("mode = \"once\"\nhorizon = 2.0"),
            "optimiser.horizon",
        ),
        (with_optimiser("margin = 0.1"), "optimiser.margin"),
    ];
    for (text, field) in &cases {
        let e = err(text);
        assert!(e.contains(field), "expected `{field}` in: {e}");
    }
}

#[test]
fn runtime_record_reads_and_bad_values_name_the_field() {
    let on = format!("{HOLONOMIC}\n[runtime]\nrecord = true\n");
    assert!(Scenario::from_toml(&on, "r").unwrap().runtime.record);
    assert!(!Scenario::load("holonomic").unwrap().runtime.record);
    let e = err(&format!("{HOLONOMIC}\n[runtime]\nrecord = \"yes\"\n"));
    assert!(e.contains("runtime.record"), "{e}");
}

#[test]
fn scenario_text_hash_is_stable_and_tells_texts_apart() {
    use obsloop::scenario::{source_text, text_hash};
    let text = source_text("holonomic").unwrap();
    assert_eq!(text_hash(&text), text_hash(&text.clone()));
    assert_ne!(text_hash(&text), text_hash(&format!("{text} ")));
    // FNV-1a's published test vector: the hash is the same on every machine.
    assert_eq!(text_hash("a"), 0xaf63_dc4c_8601_ec8c);
}

/// Noise or output scales that would make the EKF refuse every update (`σ²` or `HPHᵀ` outside
/// the doubles) are load errors naming the field (issue 24); the range's ends still load.
#[test]
fn output_scales_that_would_void_every_update_are_refused() {
    let linear = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/linear-5-2-2.toml"
    ))
    .unwrap();
    let cases = [
        (
            HOLONOMIC.replace("noise_std = [0.005]", "noise_std = [1e-170]"),
            "measurement.noise_std[0]",
        ),
        (
            HOLONOMIC.replace("noise_std = [0.005]", "noise_std = [1e160]"),
            "measurement.noise_std[0]",
        ),
        (
            linear.replace("noise_std = [0.01, 0.01]", "noise_std = [0.01, 1e-200]"),
            "measurement.noise_std[1]",
        ),
        (
            linear.replace("[0.0, 0.0, 1.0, 0.0, 1.0]]", "[0.0, 0.0, 1.0, 0.0, 1e200]]"),
            "measurement.c[1][4]",
        ),
    ];
    for (text, field) in &cases {
        let e = err(text);
        assert!(e.contains(field), "expected `{field}` in: {e}");
    }
    for ok in ["1e-150", "1e150"] {
        let text = HOLONOMIC.replace("noise_std = [0.005]", &format!("noise_std = [{ok}]"));
        assert!(Scenario::from_toml(&text, "t").is_ok(), "{ok}");
    }
}
