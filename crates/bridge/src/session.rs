//! A Zenoh session from the command line: `--zenoh` is an endpoint to connect to
//! (`tcp/host:port`, several separated by commas) or a Zenoh config file (`*.json5`), and
//! `--zenoh-listen` endpoints to accept connections on.

use std::path::Path;

use zenoh::{Config, Session, Wait};

use obsloop_core::error::Error;

/// How one end reaches the other.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ZenohArgs {
    /// Zenoh endpoint(s) to connect to (`tcp/192.168.1.5:7447`, comma-separated), or a Zenoh
    /// config file (`.json5`) used as it is.
    #[arg(long, value_name = "ENDPOINT|CONFIG")]
    pub zenoh: Option<String>,
    /// Endpoint(s) to listen on for the other end (`tcp/0.0.0.0:7447`, comma-separated).
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh_listen: Option<String>,
}

impl ZenohArgs {
    pub fn is_set(&self) -> bool {
        self.zenoh.is_some() || self.zenoh_listen.is_some()
    }
}

/// Opens a peer session. Without a config file, multicast scouting is off and the session
/// listens only where told: the ends meet only where they were pointed, never a stray peer
/// on the LAN. A far side that is not up yet is retried in the background.
pub fn open(args: &ZenohArgs) -> Result<Session, Error> {
    let config = match args.zenoh.as_deref() {
        Some(c) if c.ends_with(".json5") || c.ends_with(".json") || Path::new(c).is_file() => {
            Config::from_file(c).map_err(|e| Error::Input(format!("--zenoh {c}: {e}")))?
        }
        connect => explicit(connect, args.zenoh_listen.as_deref())?,
    };
    zenoh::open(config)
        .wait()
        .map_err(|e| Error::Failed(format!("zenoh session: {e}")))
}

fn explicit(connect: Option<&str>, listen: Option<&str>) -> Result<Config, Error> {
    let mut c = Config::default();
    let list = |s: Option<&str>| {
        let eps: Vec<&str> = s
            .map(|s| s.split(',').map(str::trim).collect())
            .unwrap_or_default();
        serde_json::to_string(&eps).unwrap_or_default()
    };
    let settings = [
        ("mode", "\"peer\"".to_string()),
        ("scouting/multicast/enabled", "false".into()),
        ("connect/endpoints", list(connect)),
        ("listen/endpoints", list(listen)),
        // Open at once and keep trying in the background: the far side may come later (a zero
        // timeout would try once only).
        ("connect/timeout_ms", "-1".into()),
        ("connect/exit_on_failure", "false".into()),
    ];
    for (key, value) in settings {
        c.insert_json5(key, &value).map_err(|e| {
            let flag = if key.starts_with("listen") {
                "--zenoh-listen"
            } else {
                "--zenoh"
            };
            Error::Input(format!("{flag}: {value}: {e}"))
        })?;
    }
    Ok(c)
}
