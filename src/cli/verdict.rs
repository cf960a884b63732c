//! The line `gains push` prints for the controller's verdict on a gain set, pushed locally or
//! through a remote run's bridge: one wording, and one exit code (2) for a refusal.

use super::CliError;

/// The controller's verdict on a gain set.
pub enum Verdict<'a> {
    InEffect { tick: u64, latency_ns: u64 },
    Refused(&'a str),
}

/// What `gains push` reports, locally or over Zenoh (`via` adds how the verdict came back):
/// the line to print, or the controller's refusal (exit 2).
pub fn verdict_line(version: u64, v: Verdict<'_>, via: &str) -> Result<String, CliError> {
    match v {
        Verdict::InEffect { tick, latency_ns } => Ok(format!(
            "gain set v{version} took effect at tick {tick} ({:.1} µs after publication{via})",
            latency_ns as f64 / 1000.0
        )),
        Verdict::Refused(reason) => Err(CliError::Input(format!(
            "gain set v{version} rejected by the controller: {reason}"
        ))),
    }
}
