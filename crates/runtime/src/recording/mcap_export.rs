//! A recording as an MCAP file (`obsloop export --mcap`, `obsloop run --record --mcap`), for
//! Foxglove, PlotJuggler, Rerun and the `mcap` CLI.
//!
//! Every recorded topic is a channel `/<topic>` with a JSON schema (`jsonschema`) and JSON
//! messages (`json`). Both come from the message structs of [`crate::wire::msg`] (`serde::Serialize`
//! and `schemars::JsonSchema`), so the file cannot describe a layout other than the one that
//! was sent. A message's log time and publish time are its publish time (`t_pub_ns`; the
//! receive time for a gain status, which carries none, or where a sender left it 0), on
//! CLOCK_MONOTONIC like every time inside the messages. Its sequence is the tick (a gain set's:
//! its version).
//!
//! Three derived channels make the recording plottable without set-up: `/plot/state`
//! (`x0..x{n-1}`), `/plot/estimate` (`xhat0..`) and `/plot/error` (`e0.. = x̂ − x` at the same
//! tick, and `norm`, its Euclidean norm): flat scalars, so each is one click in a Plot panel.
//!
//! The file is written to a temporary name beside the output and renamed over it only once it
//! is complete: a failed export never leaves a half-written file in place of a good one.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use schemars::JsonSchema;
use serde::Serialize;
use serde_json::{Map, Value, json};

use obsloop_core::error::Error;

use crate::observe::report::McapReport;
use crate::recording::record::{Payload, SCENARIO_FILE};
use crate::recording::replay::Recorded;
use crate::run_dir::RunDir;
use crate::wire::msg::{EstimateMsg, Plain, StateMsg, type_name};

/// The schema encoding of every channel.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// The message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "json";
/// The derived channel of the state as flat scalars `x0..x{n-1}`.
pub const PLOT_STATE: &str = "/plot/state";
/// The derived channel of the estimate as flat scalars `xhat0..`.
pub const PLOT_ESTIMATE: &str = "/plot/estimate";
/// The derived channel of the estimate error `e = x̂ − x` at the same tick, and its `norm`.
pub const PLOT_ERROR: &str = "/plot/error";
/// The MCAP metadata record holding the recording's `meta.json` fields.
pub const METADATA_NAME: &str = "obsloop";

/// The channel of a recorded topic.
pub fn channel_name<T: Payload>() -> String {
    format!("/{}", T::RECORDED.as_str())
}

/// Writes `rec` to `out` (replacing it only when the whole file is written). Refuses a recording
/// that is not whole: an MCAP file would pass it off as complete.
pub fn export(rec: &Recorded, out: &Path) -> Result<McapReport, Error> {
    if let Some((topic, why)) = rec.incomplete.first() {
        let file = RunDir::new(&rec.run_dir).recorded(*topic);
        return Err(Error::Input(format!(
            "{}: the recording is not whole ({why}); no MCAP written",
            file.display()
        )));
    }
    let tmp = temp_path(out);
    let written = write_file(rec, out, &tmp).and_then(|report| {
        std::fs::rename(&tmp, out)
            .map_err(|e| {
                Error::Failed(format!(
                    "rename {} to {}: {e}",
                    tmp.display(),
                    out.display()
                ))
            })
            .map(|()| report)
    });
    match written {
        Ok(mut report) => {
            report.path = out.display().to_string();
            report.bytes = std::fs::metadata(out).map_or(0, |m| m.len());
            Ok(report)
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// `<dir of out>/.<name of out>.<pid>.tmp`: the same file system as `out`, so the rename is
/// atomic, and hidden, so no viewer picks it up half-written.
fn temp_path(out: &Path) -> PathBuf {
    let name = out
        .file_name()
        .map_or("out.mcap".into(), |n| n.to_string_lossy());
    let dir = out.parent().filter(|d| !d.as_os_str().is_empty());
    dir.unwrap_or(Path::new("."))
        .join(format!(".{name}.{}.tmp", std::process::id()))
}

type McapWriter = mcap::Writer<BufWriter<std::fs::File>>;

/// Writes the file at `path`, the temporary name of `out`.
fn write_file(rec: &Recorded, out: &Path, path: &Path) -> Result<McapReport, Error> {
    let fail = |e: &dyn std::fmt::Display| {
        let (out, tmp) = (out.display(), path.display());
        Error::Failed(format!("write {out} (through {tmp}): {e}"))
    };
    let file = std::fs::File::create(path).map_err(|e| fail(&e))?;
    let options = mcap::WriteOptions::new()
        .library(format!("obsloop {} (mcap-rs)", env!("CARGO_PKG_VERSION")))
        .profile("");
    let mut w = options.create(BufWriter::new(file)).map_err(|e| fail(&e))?;
    let mut report = McapReport::default();
    let mut out = Out {
        w: &mut w,
        channels: &mut report.channels,
    };
    out.topic(&rec.states).map_err(|e| fail(&e))?;
    out.topic(&rec.measurements).map_err(|e| fail(&e))?;
    out.topic(&rec.estimates).map_err(|e| fail(&e))?;
    out.topic(&rec.controls).map_err(|e| fail(&e))?;
    out.topic(&rec.gains).map_err(|e| fail(&e))?;
    out.topic(&rec.statuses).map_err(|e| fail(&e))?;
    out.plots(rec).map_err(|e| fail(&e))?;
    out.about(rec).map_err(|e| fail(&e))?;
    // `finish` writes the summary section (indexes, statistics); the inner writer is then
    // flushed and synced, so a rename publishes a file that is on disk.
    w.finish().map_err(|e| fail(&e))?;
    let file = w
        .into_inner()
        .into_inner()
        .map_err(|e| fail(&e.into_error()))?;
    file.sync_all().map_err(|e| fail(&e))?;
    Ok(report)
}

/// An export error: the MCAP writer's, or a value MCAP cannot hold.
#[derive(Debug, thiserror::Error)]
enum OutError {
    #[error(transparent)]
    Mcap(#[from] mcap::McapError),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    #[error("{topic}: {key} {value} exceeds MCAP's 32-bit sequence number")]
    Sequence {
        topic: String,
        key: &'static str,
        value: u64,
    },
}

struct Out<'a> {
    w: &'a mut McapWriter,
    channels: &'a mut BTreeMap<String, u64>,
}

/// The JSON schema of `T`, with every subschema inline (viewers differ in how far they follow
/// `$ref`).
fn schema_of<T: JsonSchema>() -> Vec<u8> {
    let schema = schemars::generate::SchemaSettings::draft07()
        .with(|s| s.inline_subschemas = true)
        .into_generator()
        .into_root_schema_for::<T>();
    serde_json::to_vec(&schema).unwrap_or_default()
}

/// The time a message is logged at: its publish time, or the receive time where it has none.
fn log_time<T: Payload>(recv_ns: u64, msg: &T) -> u64 {
    msg.t_pub_ns().filter(|&t| t != 0).unwrap_or(recv_ns)
}

fn sequence(topic: &str, key: &'static str, value: u64) -> Result<u32, OutError> {
    u32::try_from(value).map_err(|_| OutError::Sequence {
        topic: topic.to_string(),
        key,
        value,
    })
}

impl Out<'_> {
    fn channel(&mut self, topic: &str, schema_name: &str, schema: &[u8]) -> Result<u16, OutError> {
        let schema = self.w.add_schema(schema_name, SCHEMA_ENCODING, schema)?;
        let id = self
            .w
            .add_channel(schema, topic, MESSAGE_ENCODING, &BTreeMap::new())?;
        // Listed even when empty: the channel list is the recording's topic list.
        self.channels.insert(topic.to_string(), 0);
        Ok(id)
    }

    fn message(
        &mut self,
        channel_id: u16,
        topic: &str,
        (sequence, log_time): (u32, u64),
        data: &[u8],
    ) -> Result<(), OutError> {
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence,
            log_time,
            publish_time: log_time,
        };
        self.w.write_to_known_channel(&header, data)?;
        *self.channels.entry(topic.to_string()).or_default() += 1;
        Ok(())
    }

    /// One recorded topic, in the order received.
    fn topic<T: Payload + Serialize + JsonSchema>(
        &mut self,
        samples: &[(u64, T)],
    ) -> Result<(), OutError> {
        let topic = channel_name::<T>();
        let id = self.channel(&topic, type_name::<T>(), &schema_of::<T>())?;
        let mut data = Vec::new();
        for (recv_ns, msg) in samples {
            data.clear();
            serde_json::to_writer(&mut data, msg)?;
            let seq = sequence(&topic, T::KEY, msg.key())?;
            self.message(id, &topic, (seq, log_time(*recv_ns, msg)), &data)?;
        }
        Ok(())
    }

    /// A plot channel: `tick` and the named scalars, one message per sample.
    fn plot<'m, T: Plain + Payload + 'm>(
        &mut self,
        topic: &str,
        names: &[String],
        rows: impl Iterator<Item = (u64, &'m T, Vec<f64>)>,
    ) -> Result<(), OutError> {
        let mut properties = Map::new();
        properties.insert(
            "tick".into(),
            json!({"type": "integer", "description": "the plant tick"}),
        );
        for name in names {
            properties.insert(name.clone(), json!({"type": ["number", "null"]}));
        }
        let schema = json!({
            "$schema": "http://json-schema.org/draft-07/schema#",
            "title": topic,
            "type": "object",
            "properties": properties,
        });
        let id = self.channel(topic, topic, &serde_json::to_vec(&schema)?)?;
        for (recv_ns, msg, values) in rows {
            let mut m = Map::new();
            m.insert("tick".into(), json!(msg.key()));
            for (name, v) in names.iter().zip(values) {
                // `json!` turns a non-finite value into null, as serde_json does everywhere.
                m.insert(name.clone(), json!(v));
            }
            let seq = sequence(topic, T::KEY, msg.key())?;
            let data = serde_json::to_vec(&Value::Object(m))?;
            self.message(id, topic, (seq, log_time(recv_ns, msg)), &data)?;
        }
        Ok(())
    }

    /// `/plot/state`, `/plot/estimate`, `/plot/error`.
    fn plots(&mut self, rec: &Recorded) -> Result<(), OutError> {
        let n = rec.scenario.n();
        let names = |p: &str| (0..n).map(|i| format!("{p}{i}")).collect::<Vec<_>>();
        let states = rec
            .states
            .iter()
            .map(|(t, s)| (*t, s, s.x.as_slice().to_vec()));
        self.plot::<StateMsg>(PLOT_STATE, &names("x"), states)?;
        let estimates = rec
            .estimates
            .iter()
            .map(|(t, e)| (*t, e, e.x_hat.as_slice().to_vec()));
        self.plot::<EstimateMsg>(PLOT_ESTIMATE, &names("xhat"), estimates)?;
        // The error at tick k: the estimate of tick k against the state of tick k, logged when
        // the estimate was published (when it could first be known). Ticks without both are
        // left out.
        let x: HashMap<u64, &StateMsg> = rec.states.iter().map(|(_, s)| (s.h.seq, s)).collect();
        let errors = rec.estimates.iter().filter_map(|(t, e)| {
            let s = x.get(&e.h.seq)?;
            let d: Vec<f64> = e
                .x_hat
                .as_slice()
                .iter()
                .zip(s.x.as_slice())
                .map(|(a, b)| a - b)
                .collect();
            let norm = d.iter().map(|v| v * v).sum::<f64>().sqrt();
            Some((*t, e, d.into_iter().chain([norm]).collect::<Vec<f64>>()))
        });
        let mut error_names = names("e");
        error_names.push("norm".into());
        self.plot::<EstimateMsg>(PLOT_ERROR, &error_names, errors)
    }

    /// The recording's settings as a metadata record and its scenario as an attachment, so the
    /// file says what run it is.
    fn about(&mut self, rec: &Recorded) -> Result<(), OutError> {
        let meta = serde_json::to_value(&rec.meta)?;
        let metadata = meta
            .as_object()
            .into_iter()
            .flatten()
            .map(|(k, v)| (k.clone(), v.as_str().map_or(v.to_string(), str::to_string)))
            .collect();
        self.w.write_metadata(&mcap::records::Metadata {
            name: METADATA_NAME.into(),
            metadata,
        })?;
        let scenario = RunDir::new(&rec.run_dir).record_scenario();
        if let Ok(text) = std::fs::read(&scenario) {
            let t = rec.states.first().map_or(0, |(t, _)| *t);
            self.w.attach(&mcap::Attachment {
                log_time: t,
                create_time: t,
                name: SCENARIO_FILE.into(),
                media_type: "application/toml".into(),
                data: Cow::Owned(text),
            })?;
        }
        Ok(())
    }
}
