//! The recorder process (`obsloop run --record`): subscribes to every topic of the run and
//! appends each sample, with its receive time, to `<run dir>/record/<topic>.bin`
//! (`crate::recording::record`).
//!
//! It is not a stage and stays off the hot path: it runs unpinned at normal priority (the
//! stages preempt it), wakes every [`POLL_NS`] or a little more, half a period off the loop's
//! ticks ([`crate::pipeline::schedule::OffTick`]), and drains each subscriber's queue, which holds
//! [`crate::wire::topics::BUFFER`] samples (more than one poll period at the highest accepted rate).
//! Memory is bounded by the subscribers' queues and one fixed write buffer per topic; a sample
//! is copied into the buffer without allocating. A write error (a full disk) stops recording
//! with a warning, and the recorder keeps draining until the run ends, so the loop never notices.
//! At its end it closes each file (`crate::recording::record`: the header gets its counts). A restarted
//! recorder (`--restart`) appends to the files after a gap marker; its report then says the
//! recording is not complete.
//! The `gain_status` blackboard is read (open, read, close, as every reader of it does, so a
//! restarted controller can recreate it) in the polls after each gain set, when its entry can
//! change, and recorded when it did.

use std::collections::BTreeMap;
use std::time::Duration;

use iceoryx2::node::Node;

use obsloop_core::error::Error;

use crate::observe::report::{Detail, RecorderReport};
use crate::processes::side::{self, SideProcess, Stopped};
use crate::recording::record::{FORMAT_VERSION, FileHeader, Payload, RecordMeta, Writer};
use crate::run_dir::RunDir;
use crate::settings::Settings;
use crate::sys::clock::now_ns;
use crate::transport::gain_status::read_gain_status;
use crate::transport::pool_rc::Ipc;
use crate::transport::ports::Input;
use crate::wire::msg::TelemetryMsg;
use crate::wire::msg::{
    ControlMsg, EstimateMsg, GainStatusMsg, GainsMsg, MeasurementMsg, StateMsg,
};
use crate::wire::stage_topics::Process;
use crate::wire::topics::Topic;

/// How often the recorder drains its queues: 10 ms is 1000 samples at the highest accepted rate,
/// a quarter of a queue.
pub const POLL_NS: u64 = 10_000_000;

/// One recorded pub/sub topic: its subscriber (which keeps the sequence bookkeeping) and its
/// file.
struct Channel<T: Payload> {
    sub: Input<T>,
    out: Writer<T>,
    /// The sample with `FLAG_LAST` was recorded (loop topics).
    last: bool,
}

impl<T: Payload> Channel<T> {
    /// Subscribes to `T`'s topic and starts its file, stamped with the scenario's `hash`.
    fn open(node: &Node<Ipc>, s: &Settings, hash: u64) -> Result<Self, Error> {
        let topic = T::RECORDED;
        Ok(Self {
            sub: Input::open(node, s.run_id(), topic, topic.as_str())?,
            out: Writer::create(
                &RunDir::new(&s.out).recorded(topic),
                &FileHeader::of::<T>(hash, s.period_ns),
            ),
            last: false,
        })
    }

    /// Records every queued sample.
    fn drain(&mut self) -> Result<(), Error> {
        let (out, last) = (&mut self.out, &mut self.last);
        self.sub
            .drain(|msg| {
                out.push(now_ns(), &msg);
                *last |= msg.stamp().is_some_and(|h| h.is_last());
            })
            .map(drop)
    }
}

/// Every topic's channel.
struct Channels {
    state: Channel<StateMsg>,
    measurement: Channel<MeasurementMsg>,
    estimate: Channel<EstimateMsg>,
    control: Channel<ControlMsg>,
    gains: Channel<GainsMsg>,
    status: Writer<GainStatusMsg>,
    status_seen: u64,
    last_status: Option<GainStatusMsg>,
    /// Polls left in which to read the board: its entry only changes in answer to a gain set
    /// (pending on receipt, in effect at the first control), so it is read for a while after
    /// each one rather than opened every poll.
    board_polls: u64,
    /// How many: half a second, or two loop periods if longer (the first control with a set
    /// comes at the next tick).
    board_window: u64,
}

/// Polls to read the board for after a gain set, at loop period `period_ns`.
fn board_window(period_ns: u64) -> u64 {
    (500_000_000 / POLL_NS).max(2 * period_ns / POLL_NS + 1)
}

impl Channels {
    fn open(node: &Node<Ipc>, s: &Settings, hash: u64) -> Result<Self, Error> {
        Ok(Self {
            state: Channel::open(node, s, hash)?,
            measurement: Channel::open(node, s, hash)?,
            estimate: Channel::open(node, s, hash)?,
            control: Channel::open(node, s, hash)?,
            gains: Channel::open(node, s, hash)?,
            status: Writer::create(
                &RunDir::new(&s.out).recorded(Topic::GainStatus),
                &FileHeader::of::<GainStatusMsg>(hash, s.period_ns),
            ),
            status_seen: 0,
            last_status: None,
            board_polls: board_window(s.period_ns),
            board_window: board_window(s.period_ns),
        })
    }

    fn drain(&mut self, node: &Node<Ipc>, run_id: &str) -> Result<(), Error> {
        self.state.drain()?;
        self.measurement.drain()?;
        self.estimate.drain()?;
        self.control.drain()?;
        let sets = self.gains.sub.seq().received;
        self.gains.drain()?;
        if self.gains.sub.seq().received != sets {
            self.board_polls = self.board_window;
        }
        if self.board_polls == 0 {
            return Ok(());
        }
        self.board_polls -= 1;
        if let Ok(st) = read_gain_status(node, run_id)
            && self.last_status != Some(st)
        {
            self.status.push(now_ns(), &st);
            self.status_seen += 1;
            self.last_status = Some(st);
        }
        Ok(())
    }

    /// The live sample: state records as ticks, the loop topics' sequence gaps as lost, the
    /// samples dropped after a write error as stale.
    fn telemetry(&self) -> TelemetryMsg {
        let loop_gaps = self.state.sub.seq().lost
            + self.measurement.sub.seq().lost
            + self.estimate.sub.seq().lost
            + self.control.sub.seq().lost;
        let dropped = self.state.out.dropped
            + self.measurement.out.dropped
            + self.estimate.out.dropped
            + self.control.out.dropped;
        TelemetryMsg {
            ticks: self.state.out.records,
            lost: loop_gaps,
            stale: dropped,
            ..TelemetryMsg::default()
        }
    }

    /// The plant's last tick has passed every loop topic.
    fn loop_over(&self) -> bool {
        self.state.last && self.measurement.last && self.estimate.last && self.control.last
    }

    /// Flushes and closes every file (its header then says it is whole).
    fn close(&mut self) {
        self.state.out.close();
        self.measurement.out.close();
        self.estimate.out.close();
        self.control.out.close();
        self.gains.out.close();
        self.status.close();
    }

    /// Recorder restarts marked in the files (the same in each: every file is appended to).
    fn gaps(&self) -> u64 {
        [
            self.state.out.gaps(),
            self.measurement.out.gaps(),
            self.estimate.out.gaps(),
            self.control.out.gaps(),
            self.gains.out.gaps(),
            self.status.gaps(),
        ]
        .into_iter()
        .max()
        .unwrap_or(0)
    }

    /// The first write error of any file.
    fn error(&self) -> Option<String> {
        [
            &self.state.out.error,
            &self.measurement.out.error,
            &self.estimate.out.error,
            &self.control.out.error,
            &self.gains.out.error,
            &self.status.error,
        ]
        .into_iter()
        .flatten()
        .next()
        .cloned()
    }

    fn report(&self, dir: String) -> RecorderReport {
        let mut samples = BTreeMap::new();
        let mut seq_gaps = BTreeMap::new();
        let mut put = |t: Topic, records: u64, gaps: u64| {
            samples.insert(t.as_str().to_string(), records);
            seq_gaps.insert(t.as_str().to_string(), gaps);
        };
        put(
            Topic::State,
            self.state.out.written,
            self.state.sub.seq().lost,
        );
        let m = &self.measurement;
        put(Topic::Measurement, m.out.written, m.sub.seq().lost);
        put(
            Topic::Estimate,
            self.estimate.out.written,
            self.estimate.sub.seq().lost,
        );
        put(
            Topic::Control,
            self.control.out.written,
            self.control.sub.seq().lost,
        );
        put(Topic::Gains, self.gains.out.written, 0);
        put(Topic::GainStatus, self.status.written, 0);
        let (error, gaps) = (self.error(), self.gaps());
        RecorderReport {
            dir,
            samples,
            seq_gaps,
            complete: error.is_none() && gaps == 0,
            gaps,
            error,
        }
    }
}

/// Writes `scenario.toml` and `meta.json` into the recording's directory.
fn write_meta(s: &Settings, text: &str, hash: u64) -> std::io::Result<()> {
    let files = RunDir::new(&s.out);
    std::fs::create_dir_all(files.record())?;
    std::fs::write(files.record_scenario(), text)?;
    let meta = RecordMeta {
        format_version: FORMAT_VERSION,
        contract_version: crate::wire::msg::CONTRACT_VERSION,
        run_id: s.run_id.clone(),
        scenario: s.scenario_name.clone(),
        scenario_hash: hash,
        rate_hz: s.rate_hz,
        period_ns: s.period_ns,
        ticks: s.ticks,
        seed: s.seed,
    };
    let json = serde_json::to_string_pretty(&meta).map_err(std::io::Error::other)?;
    std::fs::write(files.record_meta(), json)
}

/// The recorder's whole run: subscribe, record until the loop's last tick (or a stop request),
/// report ([`Recorder`], driven by [`side::run_beside`]).
pub fn run(s: &Settings) -> Result<(), Error> {
    let started = std::time::SystemTime::now();
    let node = crate::transport::node::create(s.run_id(), Process::Recorder.name())?;
    let rec = Recorder::open(&node, s)?;
    side::run_beside(&node, s, Process::Recorder, started, || Ok(Some(rec)))
}

/// The recorder with its files open: the side process [`side::drive`] runs.
struct Recorder<'a> {
    node: &'a Node<Ipc>,
    s: &'a Settings,
    ch: Channels,
    /// A write error has been warned of.
    warned: bool,
}

impl<'a> Recorder<'a> {
    /// Writes the recording's metadata (unless restarted) and opens every channel.
    fn open(node: &'a Node<Ipc>, s: &'a Settings) -> Result<Self, Error> {
        let text = &s.scenario_text;
        let hash = obsloop_core::scenario::text_hash(text);
        // A restarted recorder keeps the first one's metadata (rewriting it could lose it on a
        // full disk) and appends to its files.
        let restarted = RunDir::new(&s.out).record_meta().exists();
        if !restarted && let Err(e) = write_meta(s, text, hash) {
            eprintln!("obsloop-recorder: warning: cannot write the recording's metadata: {e}");
        }
        Ok(Self {
            node,
            s,
            ch: Channels::open(node, s, hash)?,
            warned: false,
        })
    }
}

impl SideProcess for Recorder<'_> {
    type Report = Detail;
    const POLL: Duration = Duration::from_nanos(POLL_NS);

    /// The plant's last tick has passed every loop topic.
    fn done(&self) -> bool {
        self.ch.loop_over()
    }

    fn poll(&mut self) -> Result<(), Error> {
        self.ch.drain(self.node, self.s.run_id())?;
        if !self.warned
            && let Some(e) = self.ch.error()
        {
            eprintln!("obsloop-recorder: warning: recording stopped ({e}); the loop goes on");
            self.warned = true;
        }
        Ok(())
    }

    fn telemetry(&self) -> TelemetryMsg {
        self.ch.telemetry()
    }

    /// What came in since the last poll; then every file is closed.
    fn finish(&mut self, _why: Stopped) -> Result<(), Error> {
        self.ch.drain(self.node, self.s.run_id())?;
        self.ch.close();
        Ok(())
    }

    fn report(self) -> Detail {
        let dir = RunDir::new(&self.s.out).record().display().to_string();
        Detail::Recorder(self.ch.report(dir))
    }
}
