//! A run's verdict: `failed` when the loop did not do its job or its record cannot be trusted,
//! `degraded` when it did but something was off, else `ok` (docs/failure.md, "The verdict").
//! Every limit is here.

use obsloop::fault::FaultKind;
use obsloop::runtime::Process;
use obsloop::runtime::StageTopics;
use obsloop::runtime::report::{Reason, RunSummary, Verdict};

/// Deadline misses above this fraction of the ticks degrade a run. A quiet host of this kind
/// misses 0.4–0.7 % at 1 kHz (29–54 of 8000, issue 24); a stall-prone hour stays under 2 %.
pub const DEGRADED_MISS_RATE: f64 = 0.02;
/// Ticks of zero input (stale control), or estimates stale on arrival, above this fraction of
/// the ticks degrade a run: one VM stall of a few periods costs a few ticks, not 1 %.
pub const DEGRADED_STALE_FRACTION: f64 = 0.01;
/// Measurement updates the EKF skipped above this fraction of its measurements degrade a run:
/// the estimate is then mostly prediction.
pub const DEGRADED_SKIP_FRACTION: f64 = 0.1;
/// Under `event`, a topic whose wake counter moved for fewer than this fraction of the samples
/// its subscriber received has a publisher that does not bump it: the run fails. obsloop's
/// stages bump once per sample, so theirs is exactly 1.
pub const MIN_WAKE_BUMPS_PER_SAMPLE: f64 = 0.5;
/// A final state this many times farther from the origin than the start (or than 1, for a
/// start at the origin) has diverged: the run fails.
pub const DIVERGED_FACTOR: f64 = 1e3;

/// What the verdict needs beyond the summary.
pub struct Context<'a> {
    /// The plant's start.
    pub x0: &'a [f64],
    /// What went wrong outside the processes' reports: the run could not start, a report could
    /// not be read.
    pub problems: &'a [String],
    /// Measurements the EKF handled (updates and skipped ones).
    pub ekf_measurements: u64,
    /// The first tick whose state was not finite, among the plant's last states.
    pub first_non_finite_tick: Option<u64>,
}

/// Reasons collected, each with its verdict.
#[derive(Default)]
struct Reasons(Vec<Reason>);

impl Reasons {
    fn fail(&mut self, reason: String) {
        self.0.push(Reason {
            verdict: Verdict::Failed,
            reason,
        });
    }

    fn degrade(&mut self, reason: String) {
        self.0.push(Reason {
            verdict: Verdict::Degraded,
            reason,
        });
    }
}

/// The verdict and its reasons, worst first.
pub fn judge(s: &RunSummary, cx: &Context) -> (Verdict, Vec<Reason>) {
    let mut r = Reasons::default();
    for p in cx.problems {
        r.fail(p.clone());
    }
    plant_state(s, cx, &mut r);
    stage_faults(s, &mut r);
    deaths(s, &mut r);
    wake_bumps(s, &mut r);
    recording(s, &mut r);
    degradations(s, cx, &mut r);
    let mut reasons = r.0;
    reasons.sort_by_key(|x| std::cmp::Reverse(x.verdict));
    let verdict = reasons.first().map_or(Verdict::Ok, |x| x.verdict);
    (verdict, reasons)
}

fn norm(x: &[f64]) -> f64 {
    x.iter().map(|v| v * v).sum::<f64>().sqrt()
}

/// No tick, a non-finite state, a diverged one.
fn plant_state(s: &RunSummary, cx: &Context, r: &mut Reasons) {
    if s.ticks == 0 {
        r.fail("no tick ran".into());
        return;
    }
    let x = norm(&s.state_final);
    let bound = DIVERGED_FACTOR * norm(cx.x0).max(1.0);
    if !x.is_finite() {
        let at = cx
            .first_non_finite_tick
            .map_or(String::new(), |k| format!(" from tick {k}"));
        r.fail(format!("the plant's state is not finite{at}"));
    } else if x > bound {
        r.fail(format!(
            "the plant's state diverged: ‖x‖ = {x:.3e} at the end, above {DIVERGED_FACTOR:e} × the start's"
        ));
    }
}

/// The first fault of each failing kind and process (the rest are counted).
fn stage_faults(s: &RunSummary, r: &mut Reasons) {
    let mut seen: Vec<(Process, FaultKind)> = Vec::new();
    for f in s.faults.iter().filter(|f| f.kind.fails_run()) {
        if seen.contains(&(f.process, f.kind)) {
            continue;
        }
        seen.push((f.process, f.kind));
        let n = s
            .faults
            .iter()
            .filter(|g| g.process == f.process && g.kind == f.kind)
            .count();
        let tick = f.tick.map_or("-".into(), |t| t.to_string());
        let more = if n > 1 {
            format!(" ({n} episodes)")
        } else {
            String::new()
        };
        r.fail(format!(
            "{} {} at tick {tick}: {}{more}",
            f.process,
            f.kind.as_str(),
            f.detail
        ));
    }
}

/// Deaths: the plant's or an outside stage's fail the run, as does a process that did not
/// exit 0; one restarted and finished cleanly degrades it.
fn deaths(s: &RunSummary, r: &mut Reasons) {
    for f in s.faults.iter().filter(|f| f.kind == FaultKind::Death) {
        let tick = f.tick.map_or("-".into(), |t| t.to_string());
        let restarted = s
            .processes
            .iter()
            .any(|p| p.name == f.process && p.restarts > 0 && p.exit_code == Some(0));
        if f.process == Process::Plant || s.external.contains(&f.process) {
            r.fail(format!("{} died at tick {tick} ({})", f.process, f.detail));
        } else if restarted {
            r.degrade(format!(
                "{} died at tick {tick} and was restarted",
                f.process
            ));
        }
    }
    for p in s.processes.iter().filter(|p| p.exit_code != Some(0)) {
        let code = p
            .exit_code
            .map_or("a signal".into(), |c| format!("code {c}"));
        r.fail(format!("{} (pid {}) exited with {code}", p.name, p.pid));
    }
}

/// A publisher that sends but does not bump the wake counter under `event`: its subscriber
/// finds each sample only at its futex timeout, so the loop runs late and stale.
fn wake_bumps(s: &RunSummary, r: &mut Reasons) {
    for (topic, q) in &s.sequence {
        let Some(bumps) = q.wake_bumps else { continue };
        if q.received == 0 || bumps as f64 >= MIN_WAKE_BUMPS_PER_SAMPLE * q.received as f64 {
            continue;
        }
        let sender = sender_of(q.receiver).map_or("its publisher".into(), |p| p.to_string());
        let file = q.receiver.input().map_or(String::new(), |t| {
            format!(
                " ({})",
                obsloop::runtime::wake::path(&s.run_id, t).display()
            )
        });
        r.fail(format!(
            "{topic}: the {} received {} samples but the {sender} bumped the topic's wake \
             counter{file} {bumps} times: under --wait event bump it after every sample \
             (`obsloop schema --json`, rules.wake), or each sample waits for the {}'s futex \
             timeout",
            q.receiver, q.received, q.receiver
        ));
    }
}

fn recording(s: &RunSummary, r: &mut Reasons) {
    let Some(rec) = &s.record else { return };
    if let Some(e) = &rec.error {
        r.fail(format!("the recording stopped early: {e}"));
    }
}

/// Over the host's noise, or anything recovered from.
fn degradations(s: &RunSummary, cx: &Context, r: &mut Reasons) {
    if s.interrupted {
        r.degrade("interrupted (SIGINT/SIGTERM)".into());
    }
    let ticks = s.ticks.max(1) as f64;
    if s.deadline_miss_rate > DEGRADED_MISS_RATE {
        r.degrade(format!(
            "deadline misses {:.2} % of ticks, above {} %",
            100.0 * s.deadline_miss_rate,
            100.0 * DEGRADED_MISS_RATE
        ));
    }
    for (what, n) in [
        ("ticks of zero input (stale control)", s.zero_input_ticks),
        ("estimates stale on arrival", s.stale_estimates),
    ] {
        if n as f64 > DEGRADED_STALE_FRACTION * ticks {
            r.degrade(format!(
                "{n} {what}, above {} % of the ticks",
                100.0 * DEGRADED_STALE_FRACTION
            ));
        }
    }
    let measured = cx.ekf_measurements.max(1) as f64;
    // Skips where the measurement is undefined at the estimate are the loop reaching the
    // measurement's singular point (the origin, for a bearing), not a fault of the sensor or
    // the filter.
    let skipped = s
        .ekf_skipped_updates
        .saturating_sub(s.ekf_skipped_at_singular_point);
    if skipped as f64 > DEGRADED_SKIP_FRACTION * measured {
        r.degrade(format!(
            "the EKF skipped {skipped} of {} updates (beyond {} at the measurement's singular \
             point), above {} %",
            cx.ekf_measurements,
            s.ekf_skipped_at_singular_point,
            100.0 * DEGRADED_SKIP_FRACTION
        ));
    }
    for (topic, q) in &s.sequence {
        // obsloop's own stages never reorder or repeat a tick, and the ticks they leave out
        // are the deadline misses judged above (a host stall costs a few in most runs); behind
        // an outside sender every gap counts.
        let outside = sender_of(q.receiver).is_some_and(|p| s.external.contains(&p));
        let gaps = if outside { q.gaps } else { 0 };
        if gaps + q.out_of_order + q.duplicates > 0 {
            r.degrade(format!(
                "{topic} (as the {} received it): {} ticks missing, {} out of order ({} duplicates)",
                q.receiver, q.gaps, q.out_of_order, q.duplicates
            ));
        }
    }
}

/// The loop stage that publishes what `receiver` takes: the one before it in the cycle.
fn sender_of(receiver: Process) -> Option<Process> {
    let loop_ = Process::LOOP;
    let i = loop_.iter().position(|&p| p == receiver)?;
    Some(loop_[(i + loop_.len() - 1) % loop_.len()])
}
