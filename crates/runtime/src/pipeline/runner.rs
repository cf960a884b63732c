//! The one stage runner. A stage ([`Task`]) says what it does with one input message; the runner
//! does everything else, the same way for every process of the loop:
//!
//! - **waiting**: downstream stages wait for their input with the run's strategy
//!   ([`Waiter`]: hybrid, event or spin; [`Runner::new`]); the plant, a *source* ([`Source`]:
//!   it also produces each tick's output), waits for its tick on the absolute clock instead
//!   ([`Clock`]; `Runner::source`). Which of the two a runner is, is its type ([`Trigger`]);
//! - **receiving**: every queued sample is drained in order, copied out and released at once;
//! - **sequence checks** (kept by the input port: [`SeqCheck`], [`Runner::seq`]) and **staleness** (the [`Watchdog`] rule: an input for tick
//!   `j` is stale at tick `k` when `k − j > stale_after`), with the stage's safe action;
//! - **side input**: the controller's gain sets, taken at the tick boundary, and their outcome
//!   on the `gain_status` board;
//! - **publishing**: the header forwarded, loan/write/send, the wake counter bumped (`event`);
//! - **telemetry**: the input→output delay histogram, resident memory, the live sample on the
//!   process's `telemetry/<process>` topic every tenth of a second (after the tick's output, so
//!   off its path; the task adds what only it knows, [`Task::telemetry`]), the report at exit;
//! - **shutdown**: on the plant's last tick, SIGINT/SIGTERM, an upstream that never started, or
//!   the run's end passing with upstream gone.
//!
//! The runner allocates nothing per tick: ports are opened, buffers sized and histograms bounded
//! before the first input (`tests/relay_alloc.rs`, `tests/controller_alloc.rs`).

use std::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::prelude::PortFactory;

use obsloop_core::error::Error;
use obsloop_core::fault::{BadRun, FaultKind, FaultLog, Watchdog};
use obsloop_core::scenario::WaitStrategy;

use crate::observe::report::{Counters, Detail, End, ProcessReport, Ready};
use crate::observe::telemetry::{
    Hist, LoopRss, Telemetry, announce_ready, faults_of, stats, write_report,
};
use crate::pipeline::placement::{Placement, leads_ns, place, realtime};
use crate::pipeline::schedule::{Schedule, first_tick_ns};
use crate::pipeline::waiter::{Outcome, Waiter};
use crate::settings::Settings;
use crate::sys::clock::{Mono, Pacer, now_ns, sleep_until_ns, spin_until_ns};
use crate::sys::poll::poll_for;
use crate::sys::signal::stop_requested;
use crate::transport::gain_status::StatusBoard;
use crate::transport::pool_rc::Ipc;
use crate::transport::ports::{Input, Output, open_topic};
use crate::wire::message::Stamped;
use crate::wire::msg::{ControlMsg, EstimateMsg, GainStatusMsg, GainsMsg, Header};
use crate::wire::msg::{MeasurementMsg, StateMsg, TelemetryMsg};
use crate::wire::stage_topics::{Process, StageTopics};
use crate::wire::topics::Topic;

pub use crate::transport::sequence::SeqCheck;

/// Where the loop is when a task runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct At {
    /// The plant tick in progress.
    pub k: u64,
    /// When tick `k` was due.
    pub t_tick: Mono,
    /// Now, as the runner read it once for this input or tick.
    pub now: Mono,
    /// For an input: it is stale by the staleness rule. For a source's tick: its input is in a
    /// stale episode (apply the safe action).
    pub stale: bool,
}

/// Whether a task's output is to be published now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Emit {
    /// Publish the output.
    Publish,
    /// Publish nothing this time.
    Nothing,
}

/// One stage of the loop, as the runner drives it. Implementations hold the library stage
/// (`Stage::step`) and convert between messages and its input and output; they do no I/O.
pub trait Task {
    /// The message the stage consumes.
    type Input: Stamped;
    /// The message the stage publishes.
    type Output: Stamped;
    /// Which process the stage is.
    const PROCESS: Process;
    /// An input stale on arrival is dropped (the controller) or still handed over (the sensor
    /// and the EKF, which must see every message in order).
    const DROP_STALE: bool = false;
    /// Whether the task takes gain sets at the tick boundary ([`Task::on_gains`]).
    const TAKES_GAINS: bool = false;

    /// One input. For a forwarding stage the runner then fills `output`'s header from the
    /// input's; a source only records the input here.
    fn process(&mut self, input: &Self::Input, at: &At, output: &mut Self::Output) -> Emit;

    /// A gain set arrived: returns its outcome for the `gain_status` board.
    fn on_gains(&mut self, _msg: &GainsMsg) -> Option<GainStatusMsg> {
        None
    }

    /// The output went out (its `t_pub_ns` set): an outcome to post, if any (a swap in effect).
    fn published(&mut self, _output: &Self::Output) -> Option<GainStatusMsg> {
        None
    }

    /// Files the stage leaves in the run directory at the end (time series).
    fn write_files(&self, _dir: &std::path::Path) -> std::io::Result<()> {
        Ok(())
    }

    /// Fills what only the stage knows into its telemetry sample for the tick just handled
    /// (`now`: when). Runs every tenth of a second on the loop thread: must not allocate.
    fn telemetry(&mut self, _t: &mut TelemetryMsg, _now: Mono) {}

    /// The stage's own histograms (beyond the runner's delay histogram).
    fn histograms(&self) -> Vec<&Hist> {
        Vec::new()
    }

    /// Whether an input holds what the stage can use: finite values of the run's sizes. More
    /// than `stale_after` invalid inputs in a row are an `invalid_input` fault, which fails the
    /// run (whoever sent them).
    fn valid(&self, _input: &Self::Input) -> bool {
        true
    }

    /// The stage's own faults, beside its input's staleness, and what each means.
    fn faults(&self) -> Option<(&FaultLog, &'static str)> {
        None
    }

    /// What the stage reports at the end. Runs once, after the loop: may allocate.
    fn report(&self) -> Detail;
}

/// The loop's source (the plant): a stage paced by the clock, with no input to forward. Each
/// tick it first takes that tick's inputs ([`Task::process`] only records them), then
/// produces its output ([`Source::produce`]). The runner's `Runner::source` drives it.
pub trait Source: Task {
    /// The tick, after its inputs: fills the whole output, header included.
    fn produce(&mut self, at: &At, output: &mut Self::Output) -> Emit;
}

/// What wakes a stage, the runner's second parameter: a source's tick on the absolute clock
/// ([`Clock`]) or a downstream stage's input ([`Waiter`]).
pub trait Trigger {
    /// Whether the stage is a source: paced by the clock, publishing once per tick (the others
    /// publish per input).
    const SOURCE: bool;

    /// The output for input `h` went out.
    fn saw(&mut self, _h: &Header) {}

    /// The input topic's wake-counter bumps seen (`event` strategy), where it has one.
    fn wake_bumps(&self) -> Option<u64> {
        None
    }
}

/// A source's trigger: its tick on the absolute clock, woken `lead` before it to spin.
#[derive(Debug, Clone, Copy)]
pub struct Clock {
    lead: Duration,
}

impl Trigger for Clock {
    const SOURCE: bool = true;
}

impl Trigger for Waiter {
    const SOURCE: bool = false;

    #[inline]
    fn saw(&mut self, h: &Header) {
        Waiter::saw(self, h);
    }

    fn wake_bumps(&self) -> Option<u64> {
        Waiter::wake_bumps(self)
    }
}

/// The gain-set side input: the subscriber and the board the outcomes go to.
struct GainsSide {
    sub: Input<GainsMsg>,
    board: StatusBoard,
}

/// A stage, its ports and the bookkeeping every stage shares; `W` is what wakes it: a
/// downstream stage's input ([`Waiter`], the default: [`Runner::new`]) or a source's clock
/// ([`Clock`]: [`Runner::source`]).
pub struct Runner<'s, T: Task, W: Trigger = Waiter> {
    /// The stage itself.
    pub task: T,
    s: &'s Settings,
    input: Topic,
    sub: Input<T::Input>,
    /// The output, loaned ahead at the stage's idle moment ([`Runner::idle_work`]).
    out: Output<T::Output>,
    gains: Option<GainsSide>,
    trigger: W,
    /// The input's staleness watchdog.
    pub watch: Watchdog,
    /// Runs of invalid inputs ([`Task::valid`]) and their faults.
    pub invalid: BadRun,
    invalid_log: FaultLog,
    schedule: Schedule,
    /// Input publish → output publish (forwarding stages); a source's wake-up lateness.
    pub delay: Hist,
    /// Outputs published.
    pub published: u64,
    /// Inputs already stale on arrival.
    pub stale_inputs: u64,
    rss: LoopRss,
    /// The last input with `FLAG_LAST` arrived.
    pub finished: bool,
    /// The newest published header.
    pub last: Header,
    placement: Placement,
    /// The live telemetry topic.
    pub tele: Telemetry,
    /// A live sample due (its tick and time), sent at the stage's next idle moment.
    tele_due: Option<(u64, u64)>,
}

impl<'s, T: Task, W: Trigger> Runner<'s, T, W> {
    /// Places the process (core, priority) and opens its ports on `node`; `trigger` makes what
    /// wakes it, from its input topic.
    fn open(
        node: &Node<Ipc>,
        s: &'s Settings,
        task: T,
        trigger: impl FnOnce(Topic) -> Result<W, Error>,
    ) -> Result<Self, Error> {
        let role = T::PROCESS;
        let placement = place(role, s);
        let (input, output) = (role.input(), role.output());
        let (Some(input), Some(output)) = (input, output) else {
            return Err(Error::Failed(format!("{role} is not a loop stage")));
        };
        let run_id = s.run_id();
        let sub = Input::open(node, run_id, input, input.as_str())?;
        let wake = s.wait == WaitStrategy::Event;
        let out = Output::open(node, run_id, output, wake, output.as_str())?;
        let gains = if T::TAKES_GAINS {
            Some(GainsSide {
                sub: Input::open(node, run_id, Topic::Gains, "gains")?,
                board: StatusBoard::create(node, run_id)?,
            })
        } else {
            None
        };
        let trigger = trigger(input)?;
        let stale_after = s.scenario.runtime.stale_after;
        let tele = Telemetry::open(node, run_id, role, s.period_ns)?;
        Ok(Self {
            tele,
            task,
            s,
            input,
            sub,
            out,
            gains,
            trigger,
            watch: Watchdog::new(stale_after),
            invalid: BadRun::new(stale_after),
            invalid_log: FaultLog::default(),
            schedule: Schedule::new(s.ticks),
            delay: Hist::new(if W::SOURCE { "wake" } else { role.name() }),
            published: 0,
            stale_inputs: 0,
            rss: LoopRss::new(s.rate_hz, s.ticks),
            finished: false,
            last: Header::default(),
            placement,
            tele_due: None,
        })
    }

    /// After the loop (started at `started`, ended by `end`): the last live sample, the
    /// stage's files and the process's report.
    fn finish(&mut self, started: std::time::SystemTime, end: End) -> Result<End, Error> {
        self.rss.finish();
        self.send_telemetry(self.last.seq, now_ns(), true);
        self.task
            .write_files(&self.s.out)
            .map_err(|e| Error::Failed(format!("write time series: {e}")))?;
        write_report(&self.s.out, started, &self.histograms(), self.report(end))?;
        Ok(end)
    }

    fn announce(&self, ready: Ready) -> Result<(), Error> {
        announce_ready(&self.s.out, T::PROCESS, ready)
    }
}

impl<'s, T: Task> Runner<'s, T> {
    /// A downstream stage, woken by its input: places the process (core, priority) and opens
    /// its ports on `node`.
    pub fn new(node: &Node<Ipc>, s: &'s Settings, task: T) -> Result<Self, Error> {
        Self::open(node, s, task, |input| {
            Waiter::for_stage(s, T::PROCESS, input)
        })
    }

    /// Runs the loop to its end, then writes the process's report. (`node`: a source's runner
    /// takes it too; a downstream stage needs nothing more from it.)
    pub fn run(&mut self, _node: &Node<Ipc>) -> Result<End, Error> {
        let started = std::time::SystemTime::now();
        self.announce(Ready::default())?;
        let end = self.run_downstream()?;
        self.finish(started, end)
    }

    /// A downstream stage: wait, drain, repeat until the last tick has passed through.
    fn run_downstream(&mut self) -> Result<End, Error> {
        while !self.finished {
            self.trigger.sleep_until_due();
            self.idle_work();
            let outcome = self.trigger.wait(|| self.sub.has_samples());
            match outcome {
                Outcome::Ready => {
                    self.wake()?;
                }
                Outcome::Idle => {
                    if self.idle() {
                        return Ok(End::RunOver);
                    }
                }
                Outcome::Stop => return Ok(End::Stop),
                Outcome::Silent => return Ok(End::NeverStarted),
            }
        }
        Ok(End::LastTick)
    }

    /// One wake-up with input queued: side input first (the tick boundary), then every queued
    /// input in order. Returns how many outputs were published.
    #[inline]
    pub fn wake(&mut self) -> Result<u64, Error> {
        let before = self.published;
        self.take_gains()?;
        self.drain(None)?;
        Ok(self.published - before)
    }

    /// A tick slot passed without input: flags the input stale when it is. Returns whether the
    /// run's end has passed (upstream gone for good).
    pub fn idle(&mut self) -> bool {
        match self.schedule.now() {
            Some((k, now)) => {
                self.watch.check(k, now);
                self.schedule.past_end(now)
            }
            None => false,
        }
    }
}

impl<'s, T: Task, W: Trigger> Runner<'s, T, W> {
    /// The input's sequence bookkeeping (kept by its port).
    #[inline]
    pub fn seq(&self) -> SeqCheck {
        self.sub.seq()
    }

    /// Handles every queued input; `tick` is the source's own tick (else the schedule's).
    #[inline]
    fn drain(&mut self, tick: Option<u64>) -> Result<(), Error> {
        // `take` rather than `drain`: `on_input` needs the rest of `self` between samples.
        while let Some(msg) = self.sub.take()? {
            self.on_input(&msg, tick)?;
        }
        Ok(())
    }

    #[inline]
    fn on_input(&mut self, msg: &T::Input, tick: Option<u64>) -> Result<(), Error> {
        let h = *msg.header();
        if !W::SOURCE {
            self.rss.see(h.seq);
        }
        self.schedule.see(&h);
        self.finished |= h.is_last();
        // One clock reading per input: the schedule's own, or now for a source's given tick.
        let (k, now) = match tick {
            Some(k) => (k, now_ns()),
            None => self.schedule.now().unwrap_or((h.seq, now_ns())),
        };
        if self.invalid.see(!self.task.valid(msg)) {
            self.invalid_log.push(FaultKind::InvalidInput, k, now);
        }
        // The input's tick by its sequence number or by when it was due, whichever is newer: a
        // sequence that jumps back (an outside plant renumbering) does not make every later
        // input look old.
        let j = self.schedule.tick_of(&h).map_or(h.seq, |t| t.max(h.seq));
        let stale = self.watch.is_stale(j, k);
        if stale {
            self.stale_inputs += 1;
            if T::DROP_STALE {
                self.watch.check(k, now);
                return Ok(());
            }
        } else {
            self.watch.fresh(j, k, now);
        }
        let at = At {
            k,
            t_tick: Mono(h.t_tick_ns),
            now: Mono(now),
            stale,
        };
        let mut out = T::Output::default();
        if self.task.process(msg, &at, &mut out) == Emit::Publish {
            let oh = out.header_mut();
            *oh = Header {
                t_prev_pub_ns: h.t_pub_ns,
                flags: oh.flags | h.flags,
                ..h
            };
            self.publish(out)?;
            let delay = self.last.t_pub_ns.saturating_sub(h.t_pub_ns);
            self.delay.record_ns(delay);
            self.tele.delay.record_ns(delay);
            self.trigger.saw(&h);
            if self.tele.due(h.seq) {
                self.tele_due = Some((h.seq, self.last.t_pub_ns));
            }
            if self.placement.second_on_core {
                self.idle_work();
            }
        }
        Ok(())
    }

    /// The stage's idle moment, when nothing on its core waits for it: the live sample due, if
    /// any, and the next output's loan ([`Output::loan_ahead`]). Both take microseconds (the
    /// sample's percentiles, the loan's reclaiming of returned chunks), so where that moment is
    /// decides who pays for them:
    /// - the second stage on a core (`hybrid`: EKF, controller): right after its output, when
    ///   its core-mate sleeps until the next tick's lead. At its wake-up the core-mate spins at
    ///   the higher priority, so work left for then would run the moment the core-mate hands
    ///   the core over, on the data path (it was the controller's delay at every tenth of a
    ///   second: docs/measurements/2026-12-15-loop-latency.md);
    /// - any other stage: when it waits for its next input or tick, before the spin. Right
    ///   after its output its core-mate runs (`hybrid`) or, under `event`, the next stage has
    ///   preempted it at the wake-up, so its waiting moment comes after the chain.
    ///
    /// A stage that takes gain sets also takes them here, before it polls for its input: a
    /// new publisher on `gains` (each `gains push`) is connected by the first receive after it
    /// appears, which opens and maps its data segment, too slow for the data path.
    #[inline]
    fn idle_work(&mut self) {
        self.flush_telemetry();
        self.out.loan_ahead();
        // A receive failure recurs, and is reported, at the tick boundary.
        let _ = self.take_gains();
    }

    /// Sends the live sample due, if any.
    #[inline]
    fn flush_telemetry(&mut self) {
        if let Some((tick, now)) = self.tele_due.take() {
            self.send_telemetry(tick, now, false);
        }
    }

    /// The live sample for plant tick `tick`, the runner's part then the task's.
    #[inline]
    fn send_telemetry(&mut self, tick: u64, now: u64, last: bool) {
        let seq = self.seq();
        let mut t = TelemetryMsg {
            ticks: if W::SOURCE {
                self.published
            } else {
                seq.received
            },
            tick,
            window: self.tele.delay.roll(now),
            total: stats(&self.delay.h),
            lost: seq.lost,
            stale: self.stale_inputs,
            ..TelemetryMsg::default()
        };
        self.task.telemetry(&mut t, Mono(now));
        self.tele.publish(t, now, last);
    }

    /// Stamps the publish time, sends, notifies, and posts any outcome the task has for it.
    #[inline]
    fn publish(&mut self, out: T::Output) -> Result<(), Error> {
        let out = self
            .out
            .send_stamped(out, |o| o.header_mut().t_pub_ns = now_ns())?;
        self.published += 1;
        self.last = *out.header();
        if let Some(st) = self.task.published(&out)
            && let Some(g) = &self.gains
        {
            g.board.post(st);
        }
        Ok(())
    }

    /// Takes every queued gain set (the tick boundary) and posts each outcome.
    #[inline]
    fn take_gains(&mut self) -> Result<(), Error> {
        let Some(g) = &self.gains else { return Ok(()) };
        let task = &mut self.task;
        g.sub
            .drain(|msg| {
                if let Some(st) = task.on_gains(&msg) {
                    g.board.post(st);
                }
            })
            .map(drop)
    }
}

impl<'s, T: Source> Runner<'s, T, Clock> {
    /// The loop's source, woken by its clock: places the process (core, priority) and opens
    /// its ports on `node`.
    pub fn source(node: &Node<Ipc>, s: &'s Settings, task: T) -> Result<Self, Error> {
        Self::open(node, s, task, |_| {
            Ok(Clock {
                lead: Duration::from_nanos(leads_ns(s.period_ns).0),
            })
        })
    }

    /// Runs the loop to its end (waiting on `node` for the chain to connect first), then
    /// writes the process's report.
    pub fn run(&mut self, node: &Node<Ipc>) -> Result<End, Error> {
        let started = std::time::SystemTime::now();
        let end = self.run_source(node)?;
        self.finish(started, end)
    }

    /// A source: wait for the chain, then one tick per period on absolute deadlines.
    fn run_source(&mut self, node: &Node<Ipc>) -> Result<End, Error> {
        if !wait_for_chain(node, self.s)? {
            return Ok(End::Stop);
        }
        let lead = self.trigger.lead;
        let period = self.s.period_ns;
        let t0 = first_tick_ns(now_ns(), period, 20_000_000);
        self.announce(Ready {
            t0_ns: Some(t0),
            period_ns: Some(period),
            ticks: Some(self.s.ticks),
            ..Ready::default()
        })?;
        let (mut end, mut ticks_done, mut pacer) = (End::LastTick, 0, Pacer::new());
        for k in 0..self.s.ticks {
            if stop_requested() {
                end = End::Stop;
                break;
            }
            let tk = Mono(t0 + k * period);
            pacer.sleep_until((tk - lead).ns(), period);
            self.idle_work();
            spin_until_ns(tk.ns());
            self.source_tick(k, tk)?;
            ticks_done = k + 1;
        }
        // The last tick's output has no next tick to meet; wait briefly to see its answer.
        let t_end = now_ns() + (5 * period).max(20_000_000);
        while now_ns() < t_end && !self.finished && !stop_requested() {
            self.drain(Some(ticks_done))?;
            sleep_until_ns(now_ns() + 100_000);
        }
        Ok(end)
    }

    /// Tick `k` of a source, due at `tk`: inputs, the staleness check, the output.
    #[inline]
    pub fn source_tick(&mut self, k: u64, tk: Mono) -> Result<(), Error> {
        let now = now_ns();
        let late = now.saturating_sub(tk.ns());
        self.delay.record_ns(late);
        self.tele.delay.record_ns(late);
        self.drain(Some(k))?;
        self.watch.check(k, now);
        let at = At {
            k,
            t_tick: tk,
            now: Mono::now(),
            stale: self.watch.stale(),
        };
        let mut out = T::Output::default();
        if self.task.produce(&at, &mut out) == Emit::Publish {
            self.publish(out)?;
        }
        self.rss.see(k);
        if self.tele.due(k) {
            self.tele_due = Some((k, now_ns()));
        }
        Ok(())
    }
}

impl<T: Task, W: Trigger> Runner<'_, T, W> {
    fn histograms(&self) -> Vec<&Hist> {
        let mut v = vec![&self.delay];
        v.extend(self.task.histograms());
        v
    }

    fn report(&self, end: End) -> ProcessReport {
        let (rss_start_kib, rss_end_kib) = self.rss.kib();
        let seq = self.seq();
        let input = self.input.as_str();
        let mut faults = faults_of(input, self.watch.faults());
        faults.extend(faults_of(
            &format!("{input}: not finite or not of the run's sizes"),
            self.invalid_log.faults(),
        ));
        let mut faults_unlisted = self.watch.log.unlisted + self.invalid_log.unlisted;
        if let Some((log, what)) = self.task.faults() {
            faults.extend(faults_of(what, log.faults()));
            faults_unlisted += log.unlisted;
        }
        faults.sort_by_key(|f| f.t_ns);
        ProcessReport {
            name: T::PROCESS,
            pid: std::process::id(),
            histograms: Default::default(),
            counters: Some(Counters {
                received: seq.received,
                published: self.published,
                gaps: seq.lost,
                out_of_order: seq.out_of_order,
                duplicates: seq.duplicates,
                stale_inputs: self.stale_inputs,
                stale_episodes: self.watch.episodes,
                wake_bumps: self.trigger.wake_bumps(),
            }),
            faults,
            faults_unlisted,
            end: Some(end),
            rss_start_kib,
            rss_end_kib,
            core: Some(self.placement.core),
            realtime: realtime(),
            detail: self.task.report(),
        }
    }
}

/// Waits until the whole chain is connected, so nothing published before is lost. Returns
/// `false` on a stop request.
fn wait_for_chain(node: &Node<Ipc>, s: &Settings) -> Result<bool, Error> {
    let run_id = s.run_id();
    let state = open_topic::<_, StateMsg>(node, run_id, Topic::State)?;
    let meas = open_topic::<_, MeasurementMsg>(node, run_id, Topic::Measurement)?;
    let est = open_topic::<_, EstimateMsg>(node, run_id, Topic::Estimate)?;
    let ctl = open_topic::<_, ControlMsg>(node, run_id, Topic::Control)?;
    // A recorder subscribes to every loop topic besides its stage (the plant to `control`).
    let subs = 1 + usize::from(s.record);
    let timeout = Duration::from_nanos(s.connect_timeout_ns());
    let connected = poll_for(timeout, Duration::from_millis(1), || {
        let ready = state.dynamic_config().number_of_subscribers() >= subs
            && meas.dynamic_config().number_of_publishers() >= 1
            && meas.dynamic_config().number_of_subscribers() >= subs
            && est.dynamic_config().number_of_publishers() >= 1
            && est.dynamic_config().number_of_subscribers() >= subs
            && ctl.dynamic_config().number_of_publishers() >= 1
            && ctl.dynamic_config().number_of_subscribers() >= subs;
        if ready {
            return Some(true);
        }
        stop_requested().then_some(false)
    });
    connected.ok_or_else(|| {
        Error::Failed(format!(
            "sensor, ekf, controller (and recorder) did not all connect within {} s (--connect-timeout)",
            s.connect_timeout_s
        ))
    })
}
