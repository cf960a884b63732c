//! `obsloop optimise` end to end: the parallel starts and Hessian columns give the same result
//! on any number of threads, and bad `--threads` or `[optimiser] gradient` values exit 2 naming
//! what is wrong.

use std::process::Command;

fn obsloop(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_obsloop"))
        .args(args)
        .output()
        .expect("run obsloop")
}

fn optimise_json(scenario: &str, restarts: &str, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "optimise",
        "--scenario",
        scenario,
        "--restarts",
        restarts,
        "--json",
    ];
    args.extend_from_slice(extra);
    let out = obsloop(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn holonomic_with_three_restarts_gives_the_same_gains_on_one_and_two_threads() {
    let one = optimise_json("holonomic", "3", &["--threads", "1"]);
    let two = optimise_json("holonomic", "3", &["--threads", "2"]);
    assert_eq!(one["threads"], 1);
    assert_eq!(two["threads"], 2);
    assert_eq!(one["starts"].as_array().unwrap().len(), 4);
    // Bit for bit: every start is the same search on its own evaluator, and the best is chosen
    // in start order; every column of the Hessian is the same pair of gradients.
    for key in [
        "k",
        "j",
        "starts",
        "iterations",
        "evaluations",
        "gradient",
        "hessian_min_eig",
        "hessian_max_eig",
        "hessian_curvature",
        "hessian_free",
    ] {
        assert_eq!(one[key], two[key], "{key} differs between 1 and 2 threads");
    }
    eprintln!(
        "holonomic, 3 restarts: {:.2} s on 1 thread, {:.2} s on 2",
        one["elapsed_s"].as_f64().unwrap(),
        two["elapsed_s"].as_f64().unwrap()
    );
}

/// From `PARALLEL_HESSIAN_FROM_STATES` states the Hessian's columns run on the threads (below it,
/// serially whatever `--threads` says): auv-range has 4.
#[test]
fn the_parallel_hessian_columns_equal_the_serial_ones() {
    assert_eq!(obsloop::optimiser::PARALLEL_HESSIAN_FROM_STATES, 4);
    let one = optimise_json("auv-range", "0", &["--threads", "1"]);
    let two = optimise_json("auv-range", "0", &["--threads", "2"]);
    assert!(!one["hessian_free"].as_array().unwrap().is_empty());
    for key in [
        "k",
        "j",
        "hessian_min_eig",
        "hessian_max_eig",
        "hessian_curvature",
        "hessian_free",
    ] {
        assert_eq!(one[key], two[key], "{key} differs between 1 and 2 threads");
    }
}

#[test]
fn zero_threads_exits_2_naming_the_flag() {
    let out = obsloop(&["optimise", "--scenario", "holonomic", "--threads", "0"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--threads"));
}

#[test]
fn unknown_gradient_method_exits_2_naming_the_field() {
    let dir = std::env::temp_dir().join(format!("obsloop-cli-optimise-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad-gradient.toml");
    let text = obsloop::scenario::source_text("holonomic").unwrap();
    let text = if text.contains("[optimiser]") {
        text.replace("[optimiser]", "[optimiser]\ngradient = \"sideways\"")
    } else {
        format!("{text}\n[optimiser]\ngradient = \"sideways\"\n")
    };
    std::fs::write(&path, text).unwrap();
    let out = obsloop(&["optimise", "--scenario", path.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("gradient") && err.contains("sideways"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `--no-hessian` skips only the second-order check: the search, its gains and `J` are the same
/// bit for bit, and the curvature says it was not checked rather than guessing.
#[test]
fn no_hessian_gives_the_same_result_and_says_the_curvature_is_unchecked() {
    let with = optimise_json("holonomic", "0", &["--threads", "1"]);
    let without = optimise_json("holonomic", "0", &["--threads", "1", "--no-hessian"]);
    for key in ["k", "j", "starts", "iterations", "evaluations", "gradient"] {
        assert_eq!(with[key], without[key], "{key} differs with --no-hessian");
    }
    assert_ne!(with["hessian_curvature"], "unchecked");
    assert!(with["hessian_min_eig"].is_number());
    assert_eq!(without["hessian_curvature"], "unchecked");
    assert!(without["hessian_min_eig"].is_null());
    assert!(without["hessian_max_eig"].is_null());
}
