//! The one runner of the processes beside the loop, as [`crate::pipeline::runner`] is the loop stages'
//! one. A side process ([`SideProcess`]) says what one poll does, when it is done, what it
//! finishes with and what it reports; [`drive`] does the rest, the same way for each:
//!
//! - **the loop**: until the process is done, SIGINT/SIGTERM, or a deadline ([`Pace::until`]),
//!   whichever comes first (checked in that order before every poll);
//! - **pacing**: the next poll [`SideProcess::POLL`] or a little more after a poll, half a
//!   period off the plant's ticks in a run's directory ([`OffTick`]), at the plain interval
//!   elsewhere; the process waits for it its own way ([`SideProcess::wait`]);
//! - **telemetry**: with a telemetry topic, the process's live sample after a poll once per
//!   [`TELEMETRY_PERIOD_NS`], and its last one (flagged) after its final drain.
//!
//! The processes of a run (the optimiser, the recorder) go through [`run_beside`], which adds
//! what they share around the loop: the ready file, the telemetry topic and off-tick pacing, and
//! the report file ([`ProcessReport::beside`]). The bridge is no process of a run: it calls
//! [`drive`] itself and turns why it stopped into its own report.
//!
//! The driver allocates nothing per poll: what a poll costs is the process's own.

use std::path::Path;
use std::time::Duration;
use std::time::SystemTime;

use iceoryx2::node::Node;

use obsloop_core::error::Error;

use crate::observe::report::{Detail, ProcessReport, Ready};
use crate::observe::telemetry::{TELEMETRY_HZ, Telemetry, announce_ready, rss_kib, write_report};
use crate::pipeline::schedule::OffTick;
use crate::settings::Settings;
use crate::sys::clock::{Mono, now_ns, sleep_until_ns};
use crate::sys::signal::stop_requested;
use crate::transport::pool_rc::Ipc;
use crate::wire::msg::TelemetryMsg;
use crate::wire::stage_topics::Process;

/// How often a side process's live sample goes out, at most: 1 / [`TELEMETRY_HZ`].
pub const TELEMETRY_PERIOD_NS: u64 = 1_000_000_000 / TELEMETRY_HZ;

/// Why a side process's loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stopped {
    /// The process was done ([`SideProcess::done`]): the loop, or the run, is over.
    Done,
    /// SIGINT/SIGTERM.
    Signal,
    /// The deadline passed ([`Pace::until`]).
    Deadline,
}

/// A process beside the loop, as [`drive`] runs it. Implementations do their own I/O in
/// [`SideProcess::poll`]; the driver decides when.
pub trait SideProcess {
    /// What the process reports at the end.
    type Report;

    /// The interval between polls (from one poll's end to the next's start), at least.
    const POLL: Duration;

    /// Whether the process has nothing more to do (the loop's last tick recorded, the run
    /// ended). Checked before every poll, before the stop request and the deadline.
    fn done(&self) -> bool {
        false
    }

    /// One look at everything the process watches. An error ends the process.
    fn poll(&mut self) -> Result<(), Error>;

    /// Waits until `until`, the next poll's time: by default, sleeps.
    fn wait(&mut self, until: Mono) {
        sleep_until_ns(until.ns());
    }

    /// The live sample (its `process`, `sample` and `t_pub_ns` are filled in on publishing).
    /// Called only with a telemetry topic ([`Pace::with_telemetry`]).
    fn telemetry(&self) -> TelemetryMsg {
        TelemetryMsg::default()
    }

    /// The final drain, once the loop has ended (for `why`), before the last live sample and
    /// the report.
    fn finish(&mut self, _why: Stopped) -> Result<(), Error> {
        Ok(())
    }

    /// What the process reports. Runs once, after [`SideProcess::finish`]: may allocate.
    fn report(self) -> Self::Report;
}

/// How [`drive`] paces a side process: when it polls, its telemetry topic, its deadline.
pub struct Pace {
    /// Off the plant's ticks, in a run's directory; else the plain interval.
    off: Option<OffTick>,
    tele: Option<Telemetry>,
    last_tele_ns: u64,
    deadline: Option<Mono>,
}

impl Pace {
    /// Outside any run's directory: polls at the plain interval, no telemetry, no deadline.
    pub fn free() -> Self {
        Self {
            off: None,
            tele: None,
            last_tele_ns: 0,
            deadline: None,
        }
    }

    /// In the run whose directory is `dir`: polls half a period off the plant's ticks once its
    /// ready file gives their grid ([`OffTick`]).
    pub fn off_tick(dir: &Path) -> Self {
        Self {
            off: Some(OffTick::new(dir)),
            ..Self::free()
        }
    }

    /// Publishes the process's live samples on `tele`.
    pub fn with_telemetry(mut self, tele: Telemetry) -> Self {
        self.tele = Some(tele);
        self
    }

    /// Stops the process at `deadline`, if any.
    pub fn until(mut self, deadline: Option<Mono>) -> Self {
        self.deadline = deadline;
        self
    }

    /// When the poll after this one is due: `interval` or more from now.
    fn next(&mut self, interval: Duration) -> Mono {
        let interval_ns = u64::try_from(interval.as_nanos()).unwrap_or(u64::MAX);
        match &mut self.off {
            Some(off) => Mono(off.next_ns(interval_ns)),
            None => Mono::now() + interval,
        }
    }

    /// Publishes `p`'s live sample if one is due (always with `last`).
    fn live<P: SideProcess>(&mut self, p: &P, last: bool) {
        let Some(tele) = &mut self.tele else { return };
        let now = now_ns();
        if last || now - self.last_tele_ns >= TELEMETRY_PERIOD_NS {
            self.last_tele_ns = now;
            tele.publish(p.telemetry(), now, last);
        }
    }
}

/// Runs `p` until it is done, a stop request or `pace`'s deadline; then its final drain, its
/// last live sample and its report. Returns why it stopped and the report.
pub fn drive<P: SideProcess>(mut p: P, pace: &mut Pace) -> Result<(Stopped, P::Report), Error> {
    let why = loop {
        if p.done() {
            break Stopped::Done;
        }
        if stop_requested() {
            break Stopped::Signal;
        }
        if pace.deadline.is_some_and(|d| Mono::now() >= d) {
            break Stopped::Deadline;
        }
        p.poll()?;
        pace.live(&p, false);
        let next = pace.next(P::POLL);
        p.wait(next);
    };
    p.finish(why)?;
    pace.live(&p, true);
    Ok((why, p.report()))
}

/// A side process of the run (the optimiser, the recorder) on `node`, started at `started`:
/// its ready file, then `start` (the work before its first poll, such as the optimiser's first
/// gain set; `None` ends the process without a report, as on a stop request meanwhile), then
/// [`drive`] with its telemetry topic and off-tick pacing, then its report files
/// (`<name>.json`, `<name>.hlog`).
pub fn run_beside<P: SideProcess<Report = Detail>>(
    node: &Node<Ipc>,
    s: &Settings,
    process: Process,
    started: SystemTime,
    start: impl FnOnce() -> Result<Option<P>, Error>,
) -> Result<(), Error> {
    announce_ready(&s.out, process, Ready::default())?;
    let Some(p) = start()? else { return Ok(()) };
    let rss_start_kib = rss_kib();
    let tele = Telemetry::open(node, s.run_id(), process, TELEMETRY_PERIOD_NS)?;
    let mut pace = Pace::off_tick(&s.out).with_telemetry(tele);
    let (_, detail) = drive(p, &mut pace)?;
    let report = ProcessReport::beside(process, rss_start_kib, rss_kib(), detail);
    write_report(&s.out, started, &[], report)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Done after `polls` polls; counts what the driver called.
    struct Counter {
        polls: u64,
        seen: u64,
        waits: u64,
        finished: Option<Stopped>,
    }

    impl SideProcess for Counter {
        type Report = (u64, u64, Option<Stopped>);
        const POLL: Duration = Duration::from_micros(100);

        fn done(&self) -> bool {
            self.seen == self.polls
        }

        fn poll(&mut self) -> Result<(), Error> {
            self.seen += 1;
            Ok(())
        }

        fn wait(&mut self, until: Mono) {
            self.waits += 1;
            sleep_until_ns(until.ns());
        }

        fn finish(&mut self, why: Stopped) -> Result<(), Error> {
            self.finished = Some(why);
            Ok(())
        }

        fn report(self) -> Self::Report {
            (self.seen, self.waits, self.finished)
        }
    }

    fn counter(polls: u64) -> Counter {
        Counter {
            polls,
            seen: 0,
            waits: 0,
            finished: None,
        }
    }

    #[test]
    fn a_process_done_stops_before_its_next_poll_and_is_finished() {
        let (why, report) = drive(counter(3), &mut Pace::free()).unwrap();
        assert_eq!(why, Stopped::Done);
        assert_eq!(report, (3, 3, Some(Stopped::Done)));
    }

    #[test]
    fn a_deadline_stops_a_process_never_done() {
        let t0 = Mono::now();
        let mut pace = Pace::free().until(Some(t0 + Duration::from_millis(2)));
        let (why, (polls, _, finished)) = drive(counter(u64::MAX), &mut pace).unwrap();
        assert_eq!(
            (why, finished),
            (Stopped::Deadline, Some(Stopped::Deadline))
        );
        assert!(Mono::now() >= t0 + Duration::from_millis(2));
        // Paced: at most one poll per POLL.
        assert!((1..=20).contains(&polls), "{polls} polls");
    }
}
