//! The Python the outside-process tests run: a venv under `target/` that the tests make and
//! fill themselves on first use, so `cargo test --release` needs nothing installed by hand.
//! A part that cannot be had fails the test (never a skip), under CI or not.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;

/// The packages every outside-process test needs, pinned where the wire format depends on it
/// (two iceoryx2 sides connect only on the same iceoryx2 version).
pub const ICEORYX2: &str = "iceoryx2==0.10.0";

/// Serialises the set-up across the tests of one binary (pip is not safe run twice at once).
static SETUP: Mutex<()> = Mutex::new(());

/// The venv's directory (the one `.ci/run` also uses).
pub fn venv() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("target/ci-python")
}

/// A `python3` that can import each of `modules`; the venv is created and `packages` installed
/// into it when one is missing. Panics, naming what failed, when that cannot be done.
pub fn python_with(modules: &[&str], packages: &[&str]) -> Command {
    let py = venv_python(modules, packages).unwrap_or_else(|e| panic!("{e}"));
    let mut cmd = Command::new(&py);
    // Scripts that start further Python processes (`python3 ...`) find the venv's first.
    let path = std::env::var("PATH").unwrap_or_default();
    cmd.env("PATH", format!("{}:{path}", venv().join("bin").display()));
    cmd
}

/// The venv's `python3`, made and furnished as [`python_with`] says; `Err` names what failed.
pub fn venv_python(modules: &[&str], packages: &[&str]) -> Result<PathBuf, String> {
    let _g = SETUP.lock().unwrap_or_else(|e| e.into_inner());
    let py = venv().join("bin/python3");
    if !py.exists() {
        run(
            Command::new("python3").args(["-m", "venv"]).arg(venv()),
            "create the venv",
        )?;
    }
    if !imports(&py, modules) {
        // `python -m pip`, not the venv's `pip` script: a copied venv's script points into
        // the venv it was copied from.
        let mut pip = Command::new(&py);
        pip.args(["-m", "pip", "install", "-q"]).args(packages);
        run(&mut pip, &format!("pip install {}", packages.join(" ")))?;
        if !imports(&py, modules) {
            return Err(format!(
                "{} installed, but {py:?} still cannot import {modules:?}",
                packages.join(" ")
            ));
        }
    }
    Ok(py)
}

/// The venv's `python3` with the iceoryx2 wheel.
pub fn python() -> Command {
    python_with(&["iceoryx2"], &[ICEORYX2])
}

fn imports(py: &Path, modules: &[&str]) -> bool {
    let script = modules
        .iter()
        .map(|m| format!("import {m}"))
        .collect::<Vec<_>>()
        .join("; ");
    Command::new(py)
        .args(["-c", &script])
        .output()
        .is_ok_and(|o| o.status.success())
}

fn run(cmd: &mut Command, what: &str) -> Result<(), String> {
    let out = cmd
        .output()
        .map_err(|e| format!("cannot {what} (is python3 with venv installed?): {e}"))?;
    match out.status.success() {
        true => Ok(()),
        false => Err(format!(
            "cannot {what}: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )),
    }
}
