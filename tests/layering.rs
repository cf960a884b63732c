//! The workspace's crates are its architecture: the mathematics (`obsloop-core`) pulls in no
//! transport, terminal, plotting or command-line crate, and the runtime (`obsloop-runtime`) no
//! terminal or Zenoh. Read from `cargo tree` (normal dependencies, this host's target), so a
//! dependency added anywhere below either crate fails here.

use std::collections::BTreeSet;
use std::process::Command;

/// The names of every crate in `package`'s normal dependency tree.
fn dependencies(package: &str) -> BTreeSet<String> {
    let out = Command::new(env!("CARGO"))
        .args([
            "tree", "--locked", "-e", "normal", "--prefix", "none", "-p", package,
        ])
        .args(["--format", "{lib}"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo tree starts");
    assert!(
        out.status.success(),
        "cargo tree -p {package}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let names: BTreeSet<String> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| l.split_whitespace().next().unwrap_or("").to_string())
        .filter(|l| !l.is_empty())
        .collect();
    assert!(names.contains("nalgebra"), "{package}: {names:?}");
    names
}

fn assert_none_of(package: &str, forbidden: &[&str]) {
    let deps = dependencies(package);
    let found: Vec<_> = forbidden.iter().filter(|f| deps.contains(**f)).collect();
    assert!(found.is_empty(), "{package} depends on {found:?}");
}

#[test]
fn the_mathematics_has_no_transport_terminal_plotting_or_command_line() {
    assert_none_of(
        "obsloop-core",
        &[
            "iceoryx2",
            "clap",
            "plotters",
            "indicatif",
            "ratatui",
            "zenoh",
        ],
    );
}

#[test]
fn the_runtime_has_no_terminal_or_zenoh() {
    assert_none_of("obsloop-runtime", &["ratatui", "crossterm", "zenoh"]);
    assert!(dependencies("obsloop-runtime").contains("iceoryx2"));
}
