//! Latency histograms recorded in the loop (fixed bounds: recording never allocates), the
//! live telemetry sample each process publishes on its own topic ([`Telemetry`], read by
//! `obsloop top`), and the per-process report written once, at exit: `<name>.hlog`
//! (HdrHistogram interval log, values in ns) and `<name>.json` (a [`ProcessReport`]), read by
//! `obsloop run`.

use std::io::Write;
use std::path::Path;
use std::time::{Duration, SystemTime};

use hdrhistogram::Histogram;
use hdrhistogram::serialization::V2Serializer;
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};

use iceoryx2::node::Node;

use obsloop_core::error::Error;
use obsloop_core::fault::TickClock;

use crate::observe::report::{LatencySummary, ProcessReport, Ready, StageFault};
use crate::run_dir::RunDir;
use crate::transport::pool_rc::Ipc;
use crate::transport::ports::Output;
use crate::wire::msg::{LatencyStats, TELEMETRY_LAST, TelemetryMsg};
use crate::wire::stage_topics::Process;
use crate::wire::topics::Topic;

/// Highest recordable latency: 60 s in ns (larger values saturate).
pub const MAX_NS: u64 = 60_000_000_000;

/// A named latency histogram, in ns (1 ns to [`MAX_NS`], three significant digits).
pub struct Hist {
    /// Its name in the reports (`wake`, `ekf`, `e2e`, …).
    pub name: &'static str,
    /// The histogram, in ns.
    pub h: Histogram<u64>,
}

impl Hist {
    /// An empty histogram called `name`.
    pub fn new(name: &'static str) -> Self {
        Self {
            name,
            h: Histogram::new_with_bounds(1, MAX_NS, 3).expect("static bounds are valid"),
        }
    }

    /// Records `later − earlier` in ns (0 and negative clamp to 1 ns).
    #[inline]
    pub fn record_between(&mut self, earlier_ns: u64, later_ns: u64) {
        self.h
            .saturating_record(later_ns.saturating_sub(earlier_ns).max(1));
    }

    /// Records `ns` (0 clamps to 1 ns).
    #[inline]
    pub fn record_ns(&mut self, ns: u64) {
        self.h.saturating_record(ns.max(1));
    }

    /// The percentiles, in µs.
    pub fn summary_us(&self) -> LatencySummary {
        let q = |p: f64| self.h.value_at_quantile(p) as f64 / 1000.0;
        LatencySummary {
            count: self.h.len(),
            p50: q(0.5),
            p90: q(0.9),
            p99: q(0.99),
            p999: q(0.999),
            max: self.h.max() as f64 / 1000.0,
        }
    }
}

impl Hist {
    /// The percentiles as JSON.
    pub fn summary_json(&self) -> serde_json::Value {
        serde_json::to_value(self.summary_us()).unwrap_or_default()
    }
}

/// A histogram's count, p50, p99 and max (ns; zeros while empty). Walks the counts only up to
/// the p99 bucket, and allocates nothing.
pub fn stats(h: &Histogram<u64>) -> LatencyStats {
    if h.is_empty() {
        return LatencyStats::default();
    }
    LatencyStats {
        count: h.len(),
        p50_ns: h.value_at_quantile(0.5),
        p99_ns: h.value_at_quantile(0.99),
        max_ns: h.max(),
    }
}

/// What "the last second" of the live view is.
pub const WINDOW_NS: u64 = 1_000_000_000;
/// Telemetry samples per second, per process.
pub const TELEMETRY_HZ: u64 = 10;

/// Significant digits of the live windows. Two, not the reports' three: a window is reset every
/// second and its percentiles read ten times a second on the loop thread, and at three digits
/// its 27,000 counters made that reset a 200 KB memset, long enough that the hybrid stage doing
/// it before its input missed its slot; at two, a tenth of that (measured:
/// docs/measurements/2026-12-15-loop-latency.md).
const WINDOW_SIGFIGS: u8 = 2;

/// A histogram of the second now filling beside the figures of the last complete one: the live
/// view's "last second" (the second filling, until the first has completed).
pub struct Window {
    h: Histogram<u64>,
    started_ns: Option<u64>,
    last: Option<LatencyStats>,
}

impl Default for Window {
    fn default() -> Self {
        Self::new()
    }
}

impl Window {
    /// An empty window.
    pub fn new() -> Self {
        Self {
            h: Histogram::new_with_bounds(1, MAX_NS, WINDOW_SIGFIGS)
                .expect("static bounds are valid"),
            started_ns: None,
            last: None,
        }
    }

    /// Records `ns` (0 clamps to 1 ns).
    #[inline]
    pub fn record_ns(&mut self, ns: u64) {
        self.h.saturating_record(ns.max(1));
    }

    /// The last complete second's figures at `now_ns`, starting a new second once one has
    /// filled (`reset` keeps the counts array: no allocation).
    pub fn roll(&mut self, now_ns: u64) -> LatencyStats {
        let started = *self.started_ns.get_or_insert(now_ns);
        if now_ns.saturating_sub(started) >= WINDOW_NS {
            self.last = Some(stats(&self.h));
            self.h.reset();
            self.started_ns = Some(now_ns);
        }
        self.last.unwrap_or_else(|| stats(&self.h))
    }
}

/// A process's telemetry topic: one sample every `every` ticks, at tick multiples of it, so
/// the plant's `x` and the EKF's `x̂` are for the same tick and the view can compare them.
/// Publishing allocates nothing (`tests/telemetry_alloc.rs`); a failed send is counted, never
/// an error: telemetry must not stop the loop.
pub struct Telemetry {
    out: Output<TelemetryMsg>,
    process: Process,
    sample: u64,
    every: u64,
    next_tick: u64,
    /// Samples whose send failed.
    pub failed: u64,
    /// The stage's own latency, windowed (the runner's `delay` has it since the start).
    pub delay: Window,
}

impl Telemetry {
    /// Opens `process`'s telemetry topic; samples every `period_ns · every` ≈ 1 / [`TELEMETRY_HZ`].
    pub fn open(
        node: &Node<Ipc>,
        run_id: &str,
        process: Process,
        period_ns: u64,
    ) -> Result<Self, Error> {
        let topic = Topic::Telemetry(process);
        let out = Output::open(node, run_id, topic, false, topic.as_str())?;
        let every = (1_000_000_000 / TELEMETRY_HZ / period_ns.max(1)).max(1);
        Ok(Self {
            out,
            process,
            sample: 0,
            every,
            next_tick: 0,
            failed: 0,
            delay: Window::new(),
        })
    }

    /// Whether a sample is due at plant tick `tick`.
    #[inline]
    pub fn due(&self, tick: u64) -> bool {
        tick >= self.next_tick
    }

    /// Sends `msg` (its `process`, `sample`, `t_pub_ns` and, with `last`, its flag set here)
    /// and schedules the next sample at the next multiple of the stride after `msg.tick`.
    pub fn publish(&mut self, mut msg: TelemetryMsg, now_ns: u64, last: bool) {
        msg.process = self.process.index() as u32;
        msg.sample = self.sample;
        msg.t_pub_ns = now_ns;
        if last {
            msg.flags |= TELEMETRY_LAST;
        }
        self.sample += 1;
        self.next_tick = (msg.tick / self.every + 1) * self.every;
        if !self.out.offer(msg) {
            self.failed += 1;
        }
    }
}

/// Writes `<dir>/<name>.hlog` (the histograms) and `<dir>/<name>.json` (`report`, with the
/// histograms' percentiles filled in): every process's last act, the stage runner's and the
/// side runner's alike.
pub fn write_report(
    dir: &Path,
    started: SystemTime,
    hists: &[&Hist],
    report: ProcessReport,
) -> Result<(), Error> {
    write_report_files(dir, started, hists, report)
        .map_err(|e| Error::Failed(format!("write telemetry: {e}")))
}

fn write_report_files(
    dir: &Path,
    started: SystemTime,
    hists: &[&Hist],
    mut report: ProcessReport,
) -> std::io::Result<()> {
    let name = report.name.name();
    let elapsed = started.elapsed().unwrap_or_default();
    let mut buf = Vec::new();
    {
        let mut ser = V2Serializer::new();
        let mut log = IntervalLogWriterBuilder::new()
            .add_comment(&format!(
                "obsloop {name}: latencies in ns (max column in µs)"
            ))
            .with_start_time(started)
            .with_base_time(started)
            .with_max_value_divisor(1000.0)
            .begin_log_with(&mut buf, &mut ser)
            .map_err(std::io::Error::other)?;
        for h in hists {
            log.write_histogram(&h.h, Duration::ZERO, elapsed, Tag::new(h.name))
                .map_err(|e| std::io::Error::other(format!("{e:?}")))?;
        }
    }
    let files = RunDir::new(dir);
    std::fs::write(files.histograms(report.name), buf)?;
    report.histograms = hists
        .iter()
        .map(|h| (h.name.to_string(), h.summary_us()))
        .collect();
    let text = serde_json::to_string_pretty(&report).map_err(std::io::Error::other)?;
    std::fs::write(files.report(report.name), text)
}

/// A preallocated table of time-series rows: `push` never allocates; rows beyond the capacity
/// are dropped (the capacity is sized from the run length, so that only happens on overrun).
pub struct Series<const W: usize> {
    rows: Vec<[f64; W]>,
}

impl<const W: usize> Series<W> {
    /// An empty table with room for `n` rows.
    pub fn with_capacity(n: usize) -> Self {
        Self {
            rows: Vec::with_capacity(n),
        }
    }

    /// Appends `row`, or drops it if the table is full.
    #[inline]
    pub fn push(&mut self, row: [f64; W]) {
        if self.rows.len() < self.rows.capacity() {
            self.rows.push(row);
        }
    }

    /// Writes `header` and the first `width` cells of each row to the CSV file `path`.
    pub fn write_csv(&self, path: &Path, header: &[String], width: usize) -> std::io::Result<()> {
        let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
        writeln!(w, "{}", header.join(","))?;
        for r in &self.rows {
            let cells: Vec<String> = r[..width].iter().map(|v| format!("{v}")).collect();
            writeln!(w, "{}", cells.join(","))?;
        }
        w.flush()
    }
}

/// Every `decimation()`-th tick goes into the time series: at most ~20 000 rows per run.
pub fn decimation(ticks: u64) -> u64 {
    ticks.div_ceil(20_000).max(1)
}

/// Resident memory of this process (KiB), from `/proc/self/statm`; 0 where unavailable. Reads
/// into a stack buffer, so it can be called once from inside the loop without allocating.
pub fn rss_kib() -> u64 {
    use std::io::Read;
    let mut buf = [0u8; 128];
    let n = std::fs::File::open("/proc/self/statm")
        .and_then(|mut f| f.read(&mut buf))
        .unwrap_or(0);
    let pages = core::str::from_utf8(&buf[..n])
        .ok()
        .and_then(|t| t.split_ascii_whitespace().nth(1)?.parse::<u64>().ok())
        .unwrap_or(0);
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) }.max(0) as u64;
    pages * page / 1024
}

/// Resident memory over the loop, sampled twice while every peer is connected: once it has
/// settled (the first input at least one second, or a quarter of the run, in: every peer's
/// segment is mapped by then) and as long before the end, so the two show growth, not start-up
/// or teardown (a peer that exits first takes its mapped segment with it).
#[derive(Debug, Clone, Copy)]
pub struct LoopRss {
    start_seq: u64,
    end_seq: u64,
    start: Option<u64>,
    end: Option<u64>,
}

impl LoopRss {
    /// The sampling points of a run of `ticks` ticks at `rate_hz`.
    pub fn new(rate_hz: f64, ticks: u64) -> Self {
        let lead = (rate_hz as u64).min(ticks / 4);
        Self {
            start_seq: lead,
            end_seq: ticks.saturating_sub(lead).max(lead),
            start: None,
            end: None,
        }
    }

    /// Input `seq` arrived: samples the resident memory when it reaches a sampling point.
    #[inline]
    pub fn see(&mut self, seq: u64) {
        if self.start.is_none() && seq >= self.start_seq {
            self.start = Some(rss_kib());
        } else if self.end.is_none() && seq >= self.end_seq {
            self.end = Some(rss_kib());
        }
    }

    /// Call once the loop is over: the end sample, if the loop never got that far.
    pub fn finish(&mut self) {
        self.end.get_or_insert_with(rss_kib);
    }

    /// `(at start, at end)` in KiB.
    pub fn kib(&self) -> (Option<u64>, Option<u64>) {
        (self.start, self.end)
    }
}

/// Appends a [`Ready`] line to `<dir>/<name>.ready`: this instance has its ports open. One line
/// per start, so the launcher (and tests) can tell a restarted instance's.
pub fn announce_ready(dir: &Path, name: Process, mut ready: Ready) -> Result<(), Error> {
    ready.pid = std::process::id();
    ready.t_ns = crate::sys::clock::now_ns();
    append_ready(dir, name, &ready).map_err(|e| Error::Failed(format!("write ready file: {e}")))
}

/// Appends `ready` as it is (the launcher writes an external plant's, with its tick grid).
pub fn append_ready(dir: &Path, name: Process, ready: &Ready) -> std::io::Result<()> {
    let line = serde_json::to_string(&ready).map_err(std::io::Error::other)?;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(RunDir::new(dir).ready(name))?;
    writeln!(f, "{line}")
}

/// The lines of `<dir>/<name>.ready`, one per started instance.
pub fn ready_lines(dir: &Path, p: Process) -> Vec<Ready> {
    std::fs::read_to_string(RunDir::new(dir).ready(p))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// The plant's tick grid, from the first line of its ready file (written before tick 0).
pub fn plant_clock(dir: &Path) -> Option<TickClock> {
    let first = ready_lines(dir, Process::Plant).into_iter().next()?;
    Some(TickClock {
        t0_ns: first.t0_ns?,
        period_ns: first.period_ns.filter(|&p| p > 0)?,
    })
}

/// A watchdog's fault log as report entries (`detail`: the watched input).
pub fn faults_of(detail: &str, faults: &[obsloop_core::fault::Fault]) -> Vec<StageFault> {
    faults
        .iter()
        .map(|f| StageFault {
            kind: f.kind,
            tick: f.tick,
            t_ns: f.t_ns,
            detail: detail.to_string(),
        })
        .collect()
}
