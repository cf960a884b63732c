//! `obsloop replay RUN_DIR [--gains FILE]`: a recorded run's EKF and controller inputs through
//! the same stage code again, every output compared bit for bit (`obsloop::runtime::replay`);
//! or, with `--gains`, the recorded measurements under another gain set (a what-if). A
//! recording that is not whole (cut, duplicated, a gap from a restarted recorder, never closed)
//! is refused for the bit-for-bit replay (exit 1), each file's reason naming its tick.

use std::path::PathBuf;

use obsloop::runtime::replay::{Recorded, ReplayReport, WhatIf, replay, what_if};

use super::CliError;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A run directory written by `obsloop run --record` (it holds `record/`).
    pub run_dir: PathBuf,
    /// Replay the recorded measurements under this `[gains]` table instead, and report how the
    /// controls differ (open loop with respect to the plant).
    #[arg(long)]
    pub gains: Option<PathBuf>,
}

pub fn main(a: Args) -> Result<(), CliError> {
    let rec = Recorded::load(&a.run_dir)?;
    for (topic, why) in &rec.incomplete {
        eprintln!("obsloop replay: {}.bin is not whole: {why}", topic.as_str());
    }
    match &a.gains {
        None if !rec.incomplete.is_empty() => Err(CliError::Failed(format!(
            "the recording in {} is not whole ({}), so it cannot be replayed bit for bit",
            a.run_dir.display(),
            rec.incomplete
                .iter()
                .map(|(t, _)| t.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ))),
        Some(file) => {
            let gains = super::gains::read_gains(file)?;
            print_what_if(&a, &what_if(&rec, &gains)?);
            Ok(())
        }
        None => judge(&a, &replay(&rec)?),
    }
}

/// Prints the outcome; a divergence is a failure (exit 1).
fn judge(a: &Args, r: &ReplayReport) -> Result<(), CliError> {
    let swaps: Vec<String> = r
        .swaps
        .iter()
        .map(|(v, t)| format!("v{v} at tick {t}"))
        .collect();
    let swaps = if swaps.is_empty() {
        "none".to_string()
    } else {
        swaps.join(", ")
    };
    match &r.first {
        None => {
            println!(
                "replay {}: {} estimates and {} controls identical bit for bit, 0 divergences \
                 (gain swaps: {swaps}; {} estimates got no control, dropped stale)",
                a.run_dir.display(),
                r.estimates_compared,
                r.controls_compared,
                r.estimates_without_control
            );
            Ok(())
        }
        Some(d) => {
            println!("first divergence: {d}");
            println!(
                "{} divergences over {} estimates and {} controls (gain swaps: {swaps})",
                r.divergences, r.estimates_compared, r.controls_compared
            );
            Err(CliError::Failed(format!(
                "replay of {} diverged from the recording",
                a.run_dir.display()
            )))
        }
    }
}

fn print_what_if(a: &Args, w: &WhatIf) {
    println!(
        "what-if (open loop with respect to the plant: the recorded measurements and applied \
         controls through the EKF, the controller under {}):",
        a.gains
            .as_ref()
            .map_or(String::new(), |g| g.display().to_string())
    );
    println!(
        "{} controls compared with the recorded ones: max |Δu| {:.6e}, RMS Δu {:.6e}",
        w.controls, w.max_abs, w.rms
    );
    for (i, (max, rms)) in w.per_input.iter().enumerate() {
        println!("  u{i}: max |Δu| {max:.6e}, RMS {rms:.6e}");
    }
}
