//! Every command's `--scenario` help names every built-in scenario, from the one list
//! (`scenario::BUILTIN`), so adding a built-in cannot leave a help text behind.

use std::process::Command;

#[test]
fn every_scenario_help_names_every_built_in() {
    let mut commands = vec!["evaluate", "optimise", "simulate"];
    if cfg!(feature = "runtime") {
        commands.push("run");
    }
    for cmd in commands {
        let out = Command::new(env!("CARGO_BIN_EXE_obsloop"))
            .args([cmd, "--help"])
            .output()
            .expect("run obsloop");
        assert!(out.status.success(), "obsloop {cmd} --help failed");
        let help = String::from_utf8_lossy(&out.stdout);
        let line = help
            .lines()
            .find(|l| l.contains("Built-in scenario name"))
            .unwrap_or_else(|| panic!("obsloop {cmd} --help has no scenario help:\n{help}"));
        for (name, _) in obsloop::scenario::BUILTIN {
            assert!(
                line.contains(name),
                "obsloop {cmd}: {name} missing from {line:?}"
            );
        }
    }
}
