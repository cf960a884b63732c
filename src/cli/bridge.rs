//! `obsloop bridge` (next to the loop) and `obsloop watch` (anywhere): a run's gain sets,
//! gain status and estimates over Zenoh (`obsloop::bridge`).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use obsloop::bridge::auth::PeerKeys;
use obsloop::bridge::relay::{BridgeOptions, run};
use obsloop::bridge::remote::{Push, Seen, push, watch};
use obsloop::bridge::session::{ZenohArgs, open};
use obsloop::runtime::settings::seconds;
use obsloop::runtime::{node, signal, topics};

use super::CliError;
use super::verdict::{Verdict, verdict_line};

#[derive(Debug, clap::Args)]
pub struct BridgeArgs {
    /// The run to bridge (on this machine).
    #[arg(long)]
    pub run_id: String,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Keys file of the peers whose gain sets are accepted (`[peers] name = "<base64 key>"`).
    /// Without it every remote gain set is refused.
    #[arg(long, value_name = "KEYS.toml")]
    pub accept: Option<PathBuf>,
    /// Estimates per second sent out.
    #[arg(long, default_value_t = 10.0)]
    pub estimate_rate: f64,
    /// Stop after this many seconds (default: when the run ends).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn bridge(a: BridgeArgs) -> Result<(), CliError> {
    topics::validate_run_id(&a.run_id)?;
    check_zenoh(&a.zenoh)?;
    if !(a.estimate_rate.is_finite() && a.estimate_rate > 0.0) {
        return Err(CliError::Input(format!(
            "--estimate-rate: must be > 0 per second, got {}",
            a.estimate_rate
        )));
    }
    check_duration(a.duration)?;
    let peers = match &a.accept {
        Some(p) => PeerKeys::load(p)?,
        None => PeerKeys::default(),
    };
    node::quiet_logs();
    signal::install();
    let session = open(&a.zenoh)?;
    let opts = BridgeOptions {
        run_id: a.run_id,
        estimate_rate_hz: a.estimate_rate,
        peers,
        duration_s: a.duration,
    };
    let report = run(&session, &opts)?;
    if a.json {
        super::print_json(&report);
    } else {
        println!(
            "obsloop bridge {}: stopped ({}); {} estimates and {} statuses sent, {} gain sets \
             handed on, refused {:?}, {} Zenoh puts dropped",
            report.run_id,
            report.stopped_because,
            report.estimates_sent,
            report.statuses_sent,
            report.gain_sets_forwarded,
            report.refused,
            report.zenoh_put_errors
        );
    }
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct WatchArgs {
    /// The run to watch (through its bridge).
    #[arg(long)]
    pub run_id: String,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Stop after this many samples.
    #[arg(long)]
    pub count: Option<u64>,
}

/// Prints every sample the bridge sends out as one JSON line.
pub fn watch_cmd(a: WatchArgs) -> Result<(), CliError> {
    topics::validate_run_id(&a.run_id)?;
    check_zenoh(&a.zenoh)?;
    check_duration(a.duration)?;
    signal::install();
    let session = open(&a.zenoh)?;
    let until = a
        .duration
        .map(|s| Instant::now() + Duration::from_secs_f64(s));
    let mut seen = 0u64;
    watch(&session, &a.run_id, until, |s: Seen| {
        println!("{}", serde_json::to_string(&s).unwrap_or_default());
        seen += 1;
        a.count.is_none_or(|c| seen < c)
    })
}

pub(crate) fn check_zenoh(z: &ZenohArgs) -> Result<(), CliError> {
    if z.is_set() {
        Ok(())
    } else {
        Err(CliError::Input(
            "--zenoh ENDPOINT|CONFIG or --zenoh-listen ENDPOINT: give at least one".into(),
        ))
    }
}

fn check_duration(d: Option<f64>) -> Result<(), CliError> {
    d.map(|s| seconds("--duration", s, false)).transpose()?;
    Ok(())
}

/// How `gains push --zenoh` and `optimise --push` reach a run on another host.
#[derive(Debug, Clone, clap::Args)]
pub struct RemotePushArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// With `--zenoh`: who signs the set (a name in the keys file).
    #[arg(long)]
    pub peer: Option<String>,
    /// With `--zenoh`: the keys file holding `--peer`'s key.
    #[arg(long, value_name = "KEYS.toml")]
    pub key_file: Option<PathBuf>,
}

impl RemotePushArgs {
    /// Everything a push needs, checked before any work: the run id, an endpoint, a peer that is
    /// in the keys file.
    pub fn check(&self, run_id: &str) -> Result<(PeerKeys, &str), CliError> {
        topics::validate_run_id(run_id)?;
        check_zenoh(&self.zenoh)?;
        let need = |flag: &str| CliError::Input(format!("--zenoh needs {flag}"));
        let peer = self.peer.as_deref().ok_or_else(|| need("--peer NAME"))?;
        let file = self
            .key_file
            .as_ref()
            .ok_or_else(|| need("--key-file KEYS.toml"))?;
        let keys = PeerKeys::load(file)?;
        if keys.key(peer).is_none() {
            return Err(CliError::Input(format!(
                "--peer {peer}: not in {}",
                file.display()
            )));
        }
        Ok((keys, peer))
    }

    /// Signs `k` as `--peer`, sends it through the run's bridge and prints the verdict: exit 0
    /// in effect, 2 refused by the controller, 1 refused at the bridge or no answer.
    pub fn push(
        &self,
        run_id: &str,
        k: [Vec<f64>; 4],
        version: Option<u64>,
        timeout_s: f64,
    ) -> Result<(), CliError> {
        let (keys, peer) = self.check(run_id)?;
        let key = keys.key(peer).unwrap_or_default();
        let session = open(&self.zenoh)?;
        let p = Push {
            run_id,
            peer,
            key,
            k,
            version,
            timeout: Duration::from_secs_f64(timeout_s),
        };
        let v = push(&session, &p)?;
        let judged = if v.status.outcome == "in_effect" {
            Verdict::InEffect {
                tick: v.status.tick,
                latency_ns: v.status.latency_ns,
            }
        } else {
            Verdict::Refused(&v.status.reason)
        };
        let via = format!(
            "; verdict back over Zenoh after {:.1} ms",
            v.round_trip_s * 1e3
        );
        println!("{}", verdict_line(v.version, judged, &via)?);
        Ok(())
    }
}
