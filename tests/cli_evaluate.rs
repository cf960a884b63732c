//! `obsloop evaluate` end to end: its JSON carries the paper's closed forms, and bad input exits
//! 2 with the field named.

use std::process::Command;

fn obsloop(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_obsloop"))
        .args(args)
        .output()
        .expect("run obsloop")
}

#[test]
fn evaluate_json_has_the_papers_values() {
    let out = obsloop(&["evaluate", "--scenario", "holonomic", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let p = &v["p"];
    for (i, j, want) in [(0, 0, 1.0), (0, 1, 0.0), (1, 0, 0.0), (1, 1, 1.0)] {
        assert!((p[i][j].as_f64().unwrap() - want).abs() < 1e-9);
    }
    assert_eq!(v["u_x0"][0].as_f64().unwrap(), -4.0);
    assert!(v["care_residual"].as_f64().unwrap() <= 1e-10);
    let g = &v["gramian"];
    assert!(g["min_eig"].as_f64().unwrap().abs() < 1e-6 * g["trace"].as_f64().unwrap());
    assert!(v["j"].as_f64().unwrap() > 0.0);
    assert!(v["theorem1_margin"].as_f64().is_some());
    assert_eq!(g["matrix"].as_array().unwrap().len(), 2);
}

#[test]
fn bad_scenario_file_exits_2_naming_the_field() {
    let dir = std::env::temp_dir().join(format!("obsloop-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.toml");
    let text = obsloop::scenario::BUILTIN[0].1.replace(
        "q = [[1.0, 0.0], [0.0, 1.0]]",
        "q = [[1.0, 0.0, 0.0], [0.0, 1.0]]",
    );
    std::fs::write(&path, text).unwrap();
    let out = obsloop(&["evaluate", "--scenario", path.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("system.q"));
    let out = obsloop(&["evaluate", "--scenario", "no-such-scenario"]);
    assert_eq!(out.status.code(), Some(2));
    std::fs::remove_dir_all(&dir).ok();
}
