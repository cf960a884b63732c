//! `obsloop simulate`: one closed-loop run (plant, noisy sensor, EKF, controller) in-process.

use std::path::Path;

use obsloop::gains::{Gains, GainsTable};
use obsloop::scenario::{Scenario, SizedScenario, WithDims};
use obsloop::sim::{SimOptions, SimRun, simulate};

use super::{CliError, print_json};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A built-in scenario's name or a scenario TOML file's path.
    #[arg(long, default_value = "holonomic", help = obsloop::scenario::scenario_help())]
    pub scenario: String,
    /// Feed the controller the EKF estimate instead of the true state.
    #[arg(long)]
    pub estimate: bool,
    /// Seed of the sensor (and process) noise; the same seed gives a bit-identical run.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print the summary as one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Write the full time series (t, x, x_hat, sigma, u, y, y_valid, nis, skipped) to this CSV.
    #[arg(long, value_name = "FILE")]
    pub csv: Option<String>,
    /// Gains from a TOML file with a `[gains]` table (k1..k4 lists) instead of the scenario's.
    #[arg(long, value_name = "FILE.toml")]
    pub gains: Option<String>,
}

/// Reads the `[gains]` table of a TOML file (other tables are ignored, so an optimiser's result
/// file can be passed as is).
pub fn read_gains_file(path: &str) -> Result<GainsTable, CliError> {
    #[derive(serde::Deserialize)]
    struct File {
        gains: Option<GainsTable>,
    }
    let text = std::fs::read_to_string(Path::new(path))
        .map_err(|e| CliError::Input(format!("--gains {path}: cannot read: {e}")))?;
    let file: File = toml::from_str(&text)
        .map_err(|e| CliError::Input(format!("--gains {path}: {}", e.to_string().trim_end())))?;
    file.gains
        .ok_or_else(|| CliError::Input(format!("--gains {path}: no [gains] table (k1..k4 lists)")))
}

/// Validates `table` for `P` inputs; `origin` names where it came from in the error.
pub fn gains_for<NU: obsloop::dims::InputDim>(
    p: NU,
    table: &GainsTable,
    origin: &str,
) -> Result<Gains<NU>, CliError>
where
    nalgebra::DefaultAllocator: nalgebra::allocator::Allocator<NU>,
{
    Gains::from_table_at(p, table).map_err(|e| CliError::Input(format!("{origin}: {e}")))
}

struct Run {
    gains: Option<(GainsTable, String)>,
    opts: SimOptions,
}

impl WithDims for Run {
    type Output = Result<SimRun, CliError>;
    fn run<N: nalgebra::Dim, NU: obsloop::dims::InputDim, M: nalgebra::Dim>(
        self,
        s: &SizedScenario<N, NU, M>,
    ) -> Self::Output
    where
        nalgebra::DefaultAllocator: obsloop::dims::Alloc<N, NU, M>,
    {
        let gains = match &self.gains {
            Some((t, origin)) => gains_for(s.lqr.p(), t, origin)?,
            None => s.gains.clone(),
        };
        simulate(s, gains, &self.opts).map_err(|e| CliError::Input(e.to_string()))
    }
}

pub fn main(args: Args) -> Result<(), CliError> {
    let sc = Scenario::load(&args.scenario)?;
    let gains = match &args.gains {
        Some(path) => Some((read_gains_file(path)?, format!("--gains {path}"))),
        None => None,
    };
    let opts = SimOptions {
        seed: args.seed,
        use_estimate: args.estimate,
        ..SimOptions::default()
    };
    let run = sc.with_dims(Run { gains, opts })??;
    if let Some(path) = &args.csv {
        let write = || -> std::io::Result<()> {
            let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
            run.write_csv(&mut w)?;
            std::io::Write::flush(&mut w)
        };
        write().map_err(|e| CliError::Failed(format!("--csv {path}: {e}")))?;
    }
    let s = &run.summary;
    if args.json {
        print_json(&serde_json::to_value(s).map_err(|e| CliError::Failed(e.to_string()))?);
        return Ok(());
    }
    let feedback = if s.use_estimate {
        "EKF estimate"
    } else {
        "true state"
    };
    let fmt_vec = |v: &[f64]| {
        let parts: Vec<String> = v.iter().map(|x| format!("{x:.4e}")).collect();
        format!("[{}]", parts.join(", "))
    };
    let rows = [
        ("scenario", s.scenario.clone()),
        ("feedback", feedback.to_string()),
        ("seed", s.seed.to_string()),
        (
            "samples",
            format!("{} (T = {} s)", s.samples, s.sample_period),
        ),
        (
            "estimate_error_initial",
            format!("{:.4e}", s.estimate_error_initial),
        ),
        (
            "estimate_error_final",
            format!("{:.4e}", s.estimate_error_final),
        ),
        (
            "estimate_error_rms_last20",
            format!("{:.4e}", s.estimate_error_rms_last20),
        ),
        (
            "inside_3sigma_fraction",
            format!("{:.4}", s.inside_3sigma_fraction),
        ),
        ("state_final", fmt_vec(&s.state_final)),
        ("j (int l1 dt)", format!("{:.4}", s.j)),
        ("skipped_updates", s.skipped_updates.to_string()),
        ("invalid_readings", s.invalid_readings.to_string()),
        ("mean_nis", format!("{:.3}", s.mean_nis)),
    ];
    for (k, v) in rows {
        println!("{k:<27} {v}");
    }
    Ok(())
}
