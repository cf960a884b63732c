//! `obsloop gains push --run-id ID FILE.toml`: hands a gain set to a running loop's controller
//! and reports whether (and at which tick) it took effect.

use std::path::{Path, PathBuf};
use std::time::Duration;

use obsloop::gains::GainsTable;
use obsloop::runtime::gain_status::next_version;
use obsloop::runtime::gains_client::GainsClient;
use obsloop::runtime::msg::{GainOutcome, GainsMsg};
use obsloop::runtime::settings::seconds;
use obsloop::runtime::{node, shm, topics};
use serde::Deserialize;

use super::CliError;
use super::verdict::{Verdict, verdict_line};

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub command: GainsCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum GainsCommand {
    /// Publish the `[gains]` table (k1..k4 lists, one value per input) of FILE to run ID.
    Push(PushArgs),
}

#[derive(Debug, clap::Args)]
pub struct PushArgs {
    /// The run to push to (as given to or printed by `obsloop run`).
    #[arg(long)]
    pub run_id: String,
    /// A TOML file with a `[gains]` table.
    pub file: PathBuf,
    /// Version to publish (default: one above the highest the controller has seen). A version
    /// that is not above it is refused by the controller; 2^64 − 1, which no later set could
    /// exceed, is refused here.
    #[arg(long)]
    pub version: Option<u64>,
    /// Seconds to wait for the controller's verdict.
    #[arg(long, default_value_t = 3.0)]
    pub timeout: f64,
    /// Push from another host, through the run's `obsloop bridge`, instead of shared memory.
    #[cfg(feature = "zenoh")]
    #[command(flatten)]
    pub remote: super::bridge::RemotePushArgs,
}

#[derive(Deserialize)]
struct GainFile {
    gains: GainsTable,
}

pub fn main(args: Args) -> Result<(), CliError> {
    match args.command {
        GainsCommand::Push(p) => push(p),
    }
}

fn push(a: PushArgs) -> Result<(), CliError> {
    topics::validate_run_id(&a.run_id)?;
    seconds("--timeout", a.timeout, true)?;
    if a.version == Some(u64::MAX) {
        return Err(CliError::Input(format!(
            "--version: {} can never be exceeded, so every later gain set would be refused; \
             give at most {}",
            u64::MAX,
            u64::MAX - 1
        )));
    }
    let msg = read_gains(&a.file)?;
    #[cfg(feature = "zenoh")]
    if a.remote.zenoh.is_set() {
        let lists = msg.slices().unwrap_or_default().map(<[f64]>::to_vec);
        return a.remote.push(&a.run_id, lists, a.version, a.timeout);
    }
    shm::require_live(&a.run_id)?;
    let node = node::create(&a.run_id, "gains-push")?;
    let client = GainsClient::open(&node, &a.run_id)?;
    let no_controller =
        |_| CliError::Failed(format!("no controller is running for run `{}`", a.run_id));
    // The status board says which versions are taken.
    let status = client.status(&node).map_err(no_controller)?;
    let version = match a.version {
        Some(v) => v,
        None => next_version(&a.run_id, status.max_seen_version)?,
    };
    client.publish(msg, version)?;
    let s = client
        .await_verdict(&node, version, Duration::from_secs_f64(a.timeout))
        .ok_or_else(|| {
            CliError::Failed(format!(
                "gain set v{version} published, but the controller gave no verdict within {} s",
                a.timeout
            ))
        })?;
    let judged = match s.outcome() {
        Some(GainOutcome::InEffect) => Verdict::InEffect {
            tick: s.tick,
            latency_ns: s.latency_ns,
        },
        _ => Verdict::Refused(s.reason()),
    };
    println!("{}", verdict_line(version, judged, "")?);
    Ok(())
}

/// The `[gains]` table of `path` as a message (version and time still 0), one value per input
/// in each list.
pub fn read_gains(path: &Path) -> Result<GainsMsg, CliError> {
    let name = path.display().to_string();
    let text = std::fs::read_to_string(path)
        .map_err(|e| CliError::Input(format!("cannot read {name}: {e}")))?;
    let file: GainFile = toml::from_str(&text)
        .map_err(|e| CliError::Input(format!("{name}: {}", e.to_string().trim_end())))?;
    let g = &file.gains;
    let lists = [&g.k1[..], &g.k2[..], &g.k3[..], &g.k4[..]];
    if let Some(j) = (1..4).find(|&j| lists[j].len() != lists[0].len()) {
        return Err(CliError::Input(format!(
            "{name}: gains.k{} has {} values but gains.k1 has {}: one value per input in each",
            j + 1,
            lists[j].len(),
            lists[0].len()
        )));
    }
    GainsMsg::from_lists(0, lists).map_err(|e| CliError::Input(format!("{name}: {e}")))
}
