//! The Python package (python/): builds its wheel with maturin into a venv and runs its pytest
//! suite (python/tests) against the `obsloop` binary this build made.
//!
//! The venv is `target/ci-python` (the one `.ci/run` makes for the iceoryx2 wheel); maturin,
//! numpy, SciPy, pytest, mypy (its stubtest checks the stubs), Dask distributed and pandas (the
//! sweep driver) are installed into it when missing. Without Python, pip or the wheel the test skips, except under CI (`CI` set), where
//! that is a failure. The wheel is built in the workspace's target/ (release profile), so later
//! runs rebuild only what changed; the maths itself is compiled for it once more, since the
//! wheel's feature set (no runtime, no dev-dependencies) matches none of the test builds'.

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn target_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .map(|p| if p.is_absolute() { p } else { root().join(p) })
        .unwrap_or_else(|| root().join("target"))
}

/// Skips (prints why) outside CI, fails under CI.
fn unavailable(why: String) {
    assert!(std::env::var_os("CI").is_none(), "python package: {why}");
    eprintln!("skipping the Python package tests: {why}");
}

fn run(cmd: &mut Command, what: &str) -> Result<(), String> {
    match cmd.status() {
        Ok(s) if s.success() => Ok(()),
        Ok(s) => Err(format!("{what} failed ({s})")),
        Err(e) => Err(format!("{what}: cannot start: {e}")),
    }
}

/// `maturin build --release` into target/wheels/obsloop-py and `pip install` of that wheel (not
/// `maturin develop`, so what is tested is what a user installs: stubs and py.typed included).
fn install_wheel(py: &Path) -> Result<(), String> {
    let out = target_dir().join("wheels").join("obsloop-py");
    let _ = std::fs::remove_dir_all(&out);
    let t0 = std::time::Instant::now();
    run(
        Command::new(py)
            .args(["-m", "maturin", "build", "--release", "--quiet", "-m"])
            .arg(root().join("python").join("Cargo.toml"))
            .arg("--out")
            .arg(&out)
            .arg("--interpreter")
            .arg(py)
            .env("CARGO_TARGET_DIR", target_dir()),
        "maturin build --release",
    )?;
    eprintln!("wheel built in {:.1} s", t0.elapsed().as_secs_f64());
    let wheel = std::fs::read_dir(&out)
        .map_err(|e| format!("{}: {e}", out.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|x| x == "whl"))
        .ok_or_else(|| format!("maturin left no wheel in {}", out.display()))?;
    run(
        Command::new(py)
            .args([
                "-m",
                "pip",
                "install",
                "-q",
                "--force-reinstall",
                "--no-deps",
            ])
            .arg(&wheel),
        "pip install the wheel",
    )
}

#[test]
fn python_package_passes_its_pytest_suite() {
    // Dask distributed and pandas for the sweep driver's test on a real LocalCluster.
    let modules = [
        "maturin",
        "numpy",
        "scipy",
        "pytest",
        "mypy",
        "dask.distributed",
        "pandas",
    ];
    let packages = [
        "maturin",
        "numpy",
        "scipy",
        "pytest",
        "mypy",
        "dask[distributed]",
        "pandas",
    ];
    let py = match common::python::venv_python(&modules, &packages) {
        Ok(py) => py,
        Err(e) => return unavailable(e),
    };
    if let Err(e) = install_wheel(&py) {
        return unavailable(e);
    }
    // From the repository root: `python -m` puts the working directory on sys.path, and in
    // python/ that would shadow the installed package with its source folder (no compiled module).
    let status = Command::new(&py)
        .args([
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "python/tests",
        ])
        .current_dir(root())
        .env("OBSLOOP_BIN", env!("CARGO_BIN_EXE_obsloop"))
        .status()
        .expect("pytest: cannot start");
    assert!(status.success(), "pytest failed: {status}");
}
