//! The run's summary: every process's report (`<name>.json`, written at its exit) and the
//! launcher's own fault records merged into one [`RunSummary`], the table printed from it, and
//! the joined time series.

use obsloop::runtime::StageTopics;
use std::collections::BTreeMap;
use std::path::Path;

use obsloop::fault::{FaultKind, TickClock};
use obsloop::runtime::Process;
use obsloop::runtime::report::{
    ControllerReport, Detail, EkfReport, LatencySummary, Memory, PlantReport, ProcessEnd,
    ProcessReport, RecedingReport, RecorderReport, Recovery, RunFault, RunSummary, SeqCounts,
    Verdict, non_finite,
};
use obsloop::runtime::run_dir::RunDir;
use obsloop::runtime::telemetry::{plant_clock, ready_lines};

use super::Plan;
use super::verdict::{Context, judge};

/// A fault the launcher saw itself (a death, a restart).
#[derive(Debug, Clone)]
pub struct LauncherFault {
    pub process: Process,
    pub kind: FaultKind,
    pub t_ns: u64,
    pub detail: String,
}

/// Faults listed in the table (all are in summary.json).
const MAX_FAULT_LINES: usize = 20;

/// Histograms in the summary, in table order: (name, process that recorded it).
const HISTOGRAMS: [(&str, Process); 6] = [
    ("wake", Process::Plant),
    ("sensor", Process::Sensor),
    ("ekf", Process::Ekf),
    ("controller", Process::Controller),
    ("e2e", Process::Controller),
    ("swap", Process::Controller),
];

/// `p`'s report: `Ok(None)` if it wrote none (it died, or was never started); an error naming
/// the file if it cannot be read, which fails the run rather than dropping the report.
fn read_report(dir: &Path, p: Process) -> Result<Option<ProcessReport>, String> {
    let path = RunDir::new(dir).report(p);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(format!("{}: {e}", path.display())),
    };
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| format!("{}: unreadable report: {e}", path.display()))
}

/// Removes what an earlier run left in the same directory (reports, ready files), so this
/// run's summary is built from this run's processes only.
pub fn clear_previous(dir: &Path) {
    let files = RunDir::new(dir);
    for p in Process::ALL {
        for f in files.process_files(p) {
            let _ = std::fs::remove_file(f);
        }
    }
    let _ = std::fs::remove_dir_all(files.record());
}

/// Every process's report, by process (absent: it wrote none).
struct Reports(BTreeMap<Process, ProcessReport>);

impl Reports {
    /// The reports, and why any could not be read.
    fn read(dir: &Path) -> (Self, Vec<String>) {
        let (mut ok, mut problems) = (BTreeMap::new(), Vec::new());
        for p in Process::ALL {
            match read_report(dir, p) {
                Ok(Some(r)) => {
                    ok.insert(p, r);
                }
                Ok(None) => {}
                Err(e) => problems.push(e),
            }
        }
        (Self(ok), problems)
    }

    /// What each loop stage saw of its input topic's sequence numbers.
    fn sequence(&self) -> BTreeMap<String, SeqCounts> {
        Process::LOOP
            .iter()
            .filter_map(|&p| {
                let c = self.0.get(&p)?.counters?;
                let topic = p.input()?;
                Some((
                    topic.as_str().to_string(),
                    SeqCounts {
                        receiver: p,
                        gaps: c.gaps,
                        duplicates: c.duplicates,
                        out_of_order: c.out_of_order,
                        received: c.received,
                        wake_bumps: c.wake_bumps,
                    },
                ))
            })
            .collect()
    }

    /// Values written as `null` (not finite) in the reports' states, estimate and gains.
    fn non_finite_values(&self) -> u64 {
        let plant = self.plant();
        let tail: u64 = plant.state_tail.iter().map(|s| non_finite(&s.x)).sum();
        let gains: u64 = self
            .controller()
            .gains_final
            .iter()
            .map(|g| non_finite(g))
            .sum();
        non_finite(&plant.state_final) + tail + non_finite(&self.ekf().x_hat_final) + gains
    }

    /// The first of the plant's last states that is not finite.
    fn first_non_finite_tick(&self) -> Option<u64> {
        let plant = self.plant();
        let tail = plant.state_tail.iter();
        tail.filter(|s| non_finite(&s.x) > 0).map(|s| s.seq).min()
    }

    fn counter(&self, p: Process, f: impl Fn(&obsloop::runtime::report::Counters) -> u64) -> u64 {
        self.0.get(&p).and_then(|r| r.counters).map_or(0, |c| f(&c))
    }

    fn plant(&self) -> PlantReport {
        match self.0.get(&Process::Plant).map(|r| &r.detail) {
            Some(Detail::Plant(p)) => p.clone(),
            _ => PlantReport::default(),
        }
    }

    fn ekf(&self) -> EkfReport {
        match self.0.get(&Process::Ekf).map(|r| &r.detail) {
            Some(Detail::Ekf(e)) => e.clone(),
            _ => EkfReport::default(),
        }
    }

    fn recorder(&self) -> Option<RecorderReport> {
        match self.0.get(&Process::Recorder).map(|r| &r.detail) {
            Some(Detail::Recorder(r)) => Some(r.clone()),
            _ => None,
        }
    }

    fn controller(&self) -> ControllerReport {
        match self.0.get(&Process::Controller).map(|r| &r.detail) {
            Some(Detail::Controller(c)) => c.clone(),
            _ => ControllerReport::default(),
        }
    }

    /// The optimiser's replans, each start dated on the plant's tick grid.
    fn receding(&self, clock: Option<TickClock>) -> Option<RecedingReport> {
        let Some(Detail::Optimiser(o)) = self.0.get(&Process::Optimiser).map(|r| &r.detail) else {
            return None;
        };
        let mut r = o.receding.clone()?;
        if let Some(c) = clock {
            for rec in &mut r.replans {
                rec.start_s = Some((rec.t_ns as f64 - c.t0_ns as f64) * 1e-9);
            }
        }
        Some(r)
    }

    fn latency(&self) -> BTreeMap<String, LatencySummary> {
        HISTOGRAMS
            .iter()
            .map(|(h, p)| {
                let v = self.0.get(p).and_then(|r| r.histograms.get(*h)).copied();
                (h.to_string(), v.unwrap_or_default())
            })
            .collect()
    }

    /// Published − received per hop of the data path; `None` where an end died or reported
    /// nothing (a killed instance reports nothing, so the loss is unknown).
    fn lost_by_hop(&self, died: &dyn Fn(Process) -> bool) -> BTreeMap<String, Option<u64>> {
        let hops = Process::LOOP
            .iter()
            .zip(Process::LOOP.iter().cycle().skip(1));
        hops.map(|(&from, &to)| {
            // An external stage's report (if the launcher wrote one) has no counters.
            let counted = |p: Process| self.0.get(&p).is_some_and(|r| r.counters.is_some());
            let known = !died(from) && !died(to) && counted(from) && counted(to);
            let lost = known.then(|| {
                self.counter(from, |c| c.published)
                    .saturating_sub(self.counter(to, |c| c.received))
            });
            (format!("{from}->{to}"), lost)
        })
        .collect()
    }

    /// Samples lost: per hop published − received where both ends counted, else, where the
    /// sender runs outside obsloop and counts nothing, the gaps the receiving stage saw. A hop
    /// with a dead end adds nothing: its loss is unknown (`None` in `lost_by_hop`).
    fn lost_samples(&self, lost_by_hop: &BTreeMap<String, Option<u64>>) -> u64 {
        let hops = Process::LOOP
            .iter()
            .zip(Process::LOOP.iter().cycle().skip(1));
        // An outside stage's report (written by the launcher) has no counters; a killed
        // instance has no report at all.
        let outside = |p: Process| self.0.get(&p).is_some_and(|r| r.counters.is_none());
        hops.map(
            |(&from, &to)| match lost_by_hop.get(&format!("{from}->{to}")) {
                Some(Some(n)) => *n,
                _ if outside(from) => self.counter(to, |c| c.gaps),
                _ => 0,
            },
        )
        .sum()
    }

    /// Every fault of the run, sorted by time: the launcher's and each process's own.
    fn faults(
        &self,
        launcher: &[LauncherFault],
        tick_of: &dyn Fn(u64) -> Option<u64>,
    ) -> Vec<RunFault> {
        let mut v: Vec<RunFault> = launcher
            .iter()
            .map(|f| RunFault {
                process: f.process,
                kind: f.kind,
                tick: tick_of(f.t_ns),
                t_ns: f.t_ns,
                detail: f.detail.clone(),
            })
            .collect();
        for (p, r) in &self.0 {
            v.extend(r.faults.iter().map(|f| RunFault {
                process: *p,
                kind: f.kind,
                tick: Some(f.tick),
                t_ns: f.t_ns,
                detail: f.detail.clone(),
            }));
        }
        v.sort_by_key(|f| f.t_ns);
        v
    }

    /// ‖x̂ − x‖ at the EKF's last estimate, against the plant's state of the same tick.
    fn estimate_error_final(&self) -> Option<f64> {
        let ekf = self.ekf();
        let seq = ekf.last_seq?;
        let x = self
            .plant()
            .state_tail
            .into_iter()
            .find(|r| r.seq == seq)?
            .x;
        Some(
            x.iter()
                .zip(&ekf.x_hat_final)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                .sqrt(),
        )
    }
}

/// For each restart of a loop process: its new instance's ready time, and the first plant
/// recovery (fresh control again) after that.
fn recoveries(
    dir: &Path,
    launcher: &[LauncherFault],
    faults: &[RunFault],
    tick_of: &dyn Fn(u64) -> Option<u64>,
) -> Vec<Recovery> {
    let plant_recoveries: Vec<u64> = faults
        .iter()
        .filter(|f| f.process == Process::Plant && f.kind == FaultKind::Recovery)
        .map(|f| f.t_ns)
        .collect();
    launcher
        .iter()
        .filter(|f| f.kind == FaultKind::Restart && f.process.is_loop_stage())
        .map(|f| {
            let pid = f.detail.trim_start_matches("pid ").parse::<u32>().ok();
            let ready = ready_lines(dir, f.process)
                .into_iter()
                .find(|l| Some(l.pid) == pid)
                .map(|l| l.t_ns);
            let resumed = plant_recoveries
                .iter()
                .copied()
                .find(|&t| t >= ready.unwrap_or(f.t_ns));
            Recovery {
                process: f.process,
                ready_tick: ready.and_then(tick_of),
                resumed_tick: resumed.and_then(tick_of),
                resume_ms: ready
                    .zip(resumed)
                    .map(|(r, s)| s.saturating_sub(r) as f64 * 1e-6),
            }
        })
        .collect()
}

/// Builds the summary from the processes' reports and the launcher's records.
pub fn summarise(
    plan: &Plan,
    processes: Vec<ProcessEnd>,
    launcher_faults: &[LauncherFault],
    interrupted: bool,
    setup: Option<&str>,
) -> RunSummary {
    let s = &plan.s;
    let (reports, mut problems) = Reports::read(&s.out);
    problems.extend(setup.map(str::to_string));
    let plant = reports.plant();
    let controller = reports.controller();
    let died = |p: Process| launcher_faults.iter().any(|f| f.process == p);
    let lost_by_hop = reports.lost_by_hop(&died);
    let clock = plant_clock(&s.out);
    let tick_of = move |t_ns: u64| clock.map(|c| c.tick_at(t_ns));
    let faults = reports.faults(launcher_faults, &tick_of);
    let ticks = plant.ticks;
    let misses = plant.deadline_misses;
    let ekf = reports.ekf();
    let mut summary = RunSummary {
        run_id: s.run_id.clone(),
        verdict: Verdict::Ok,
        reasons: Vec::new(),
        scenario: s.scenario_name.clone(),
        ticks,
        rate_hz: s.rate_hz,
        duration_s: s.duration_s,
        wait: s.wait,
        pinned: s.pin,
        realtime: s.rt && reports.0.get(&Process::Plant).is_some_and(|r| r.realtime),
        external: plan.external.clone(),
        deadline_misses: misses,
        deadline_miss_rate: if ticks > 1 {
            misses as f64 / (ticks - 1) as f64
        } else {
            0.0
        },
        late_controls: plant.late_controls,
        lost_samples: reports.lost_samples(&lost_by_hop),
        sequence: reports.sequence(),
        lost_controls: lost_by_hop.get("controller->plant").copied().flatten(),
        lost_by_hop,
        out_of_order_samples: Process::LOOP
            .iter()
            .map(|&p| reports.counter(p, |c| c.out_of_order))
            .sum(),
        zero_input_ticks: plant.zero_input_ticks,
        stale_estimates: reports.counter(Process::Controller, |c| c.stale_inputs),
        ekf_skipped_updates: ekf.skipped_updates,
        ekf_skipped_at_singular_point: ekf.skipped_singular,
        gain_swaps: controller.gain_swaps.clone(),
        gain_swaps_unlisted: controller.gain_swaps_unlisted,
        gains_rejected: controller.gains_rejected,
        invalid_gains_rejected: controller.gains_rejected,
        gain_version_final: plant.gain_version_final,
        gain_version_changes: plant.gain_version_changes.clone(),
        gain_version_changes_unlisted: plant.gain_version_changes_unlisted,
        latency_us: reports.latency(),
        estimate_error_final: reports.estimate_error_final(),
        estimate_final: ekf.x_hat_final.clone(),
        state_final: plant.state_final.clone(),
        non_finite_values: reports.non_finite_values(),
        envelope_fallbacks: controller.envelope_fallbacks,
        envelope_holds: controller.envelope_holds,
        faults_unlisted: reports.0.values().map(|r| r.faults_unlisted).sum(),
        recoveries: recoveries(&s.out, launcher_faults, &faults, &tick_of),
        faults,
        restarts: processes.iter().map(|p| (p.name, p.restarts)).collect(),
        memory: reports
            .0
            .iter()
            .map(|(p, r)| Memory {
                name: *p,
                rss_start_kib: r.rss_start_kib,
                rss_end_kib: r.rss_end_kib,
            })
            .collect(),
        processes,
        interrupted,
        receding: reports.receding(clock),
        run_dir: s.out.display().to_string(),
        record: reports.recorder(),
        mcap: None,
    };
    let cx = Context {
        x0: &s.scenario.cost.x0,
        problems: &problems,
        ekf_measurements: ekf.updates + ekf.skipped_updates,
        first_non_finite_tick: reports.first_non_finite_tick(),
    };
    (summary.verdict, summary.reasons) = judge(&summary, &cx);
    summary
}

/// `timeseries.csv`: the plant's rows joined with the EKF's on `seq`.
pub(super) fn merge_time_series(dir: &Path) -> std::io::Result<()> {
    let files = RunDir::new(dir);
    let plant = std::fs::read_to_string(files.series(Process::Plant))?;
    let ekf = std::fs::read_to_string(files.series(Process::Ekf)).unwrap_or_default();
    let mut est: BTreeMap<&str, &str> = BTreeMap::new();
    let mut ekf_lines = ekf.lines();
    let ekf_header = ekf_lines
        .next()
        .map(|h| h.split_once(',').map_or("", |(_, r)| r))
        .unwrap_or("");
    for l in ekf_lines {
        if let Some((seq, rest)) = l.split_once(',') {
            est.insert(seq, rest);
        }
    }
    let mut out = String::with_capacity(plant.len() * 2);
    let mut lines = plant.lines();
    if let Some(h) = lines.next() {
        out.push_str(h);
        if !ekf_header.is_empty() {
            out.push(',');
            out.push_str(ekf_header);
        }
        out.push('\n');
    }
    let blanks = ",".repeat(ekf_header.split(',').count());
    for l in lines {
        out.push_str(l);
        let seq = l.split_once(',').map_or(l, |(s, _)| s);
        match est.get(seq) {
            Some(r) => {
                out.push(',');
                out.push_str(r);
            }
            None if !ekf_header.is_empty() => out.push_str(&blanks),
            None => {}
        }
        out.push('\n');
    }
    std::fs::write(files.timeseries(), out)
}

/// The verdict and its reasons, on one line.
pub fn verdict_line(s: &RunSummary) -> String {
    let reasons: Vec<&str> = s.reasons.iter().map(|r| r.reason.as_str()).collect();
    match reasons.is_empty() {
        true => format!("verdict {}", s.verdict.as_str()),
        false => format!("verdict {}: {}", s.verdict.as_str(), reasons.join("; ")),
    }
}

/// The human-readable report.
pub fn print_table(s: &RunSummary) {
    println!("{}", verdict_line(s));
    println!(
        "obsloop run {}: {}, {} ticks at {} Hz, wait {}{}{}",
        s.run_id,
        s.scenario,
        s.ticks,
        s.rate_hz,
        s.wait.as_str(),
        if s.pinned { ", pinned" } else { "" },
        if s.realtime { ", SCHED_FIFO" } else { "" },
    );
    println!(
        "{:<12} {:>8} {:>9} {:>9} {:>9} {:>9} {:>10}",
        "latency µs", "count", "p50", "p90", "p99", "p99.9", "max"
    );
    for (h, _) in HISTOGRAMS {
        let v = s.latency_us.get(h).copied().unwrap_or_default();
        println!(
            "{h:<12} {:>8} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>10.1}",
            v.count, v.p50, v.p90, v.p99, v.p999, v.max
        );
    }
    let wake = s.latency_us.get("wake").copied().unwrap_or_default();
    println!(
        "deadline misses {} ({:.3} %) beside the plant's own wake-up lateness p99 {:.1} µs, \
         max {:.1} µs; lost samples {}, out of order {}",
        s.deadline_misses,
        100.0 * s.deadline_miss_rate,
        wake.p99,
        wake.max,
        s.lost_samples,
        s.out_of_order_samples
    );
    print_gains_and_faults(s);
    print_health(s);
    print_record(s);
    println!("run directory: {}", s.run_dir);
}

fn print_gains_and_faults(s: &RunSummary) {
    if s.gain_swaps.is_empty() {
        println!("gain swaps: none");
    }
    for w in &s.gain_swaps {
        println!(
            "gain swap: v{} took effect at tick {} ({:.1} µs after publication)",
            w.version, w.tick, w.latency_us
        );
    }
    if s.gain_swaps_unlisted > 0 {
        println!("gain swaps: and {} more", s.gain_swaps_unlisted);
    }
    if let Some(r) = &s.receding {
        let c = &r.counts;
        println!(
            "replans every {} s over {} s: {} ran (published {}, not better {}, failed {}), \
             {} skipped (no estimate {}, non-finite {}, late {}, stop rules {})",
            r.replan_period_s,
            r.horizon_s,
            c.ran(),
            c.published,
            c.not_better,
            c.failed,
            c.skipped(),
            c.skipped_no_estimate,
            c.skipped_non_finite,
            c.skipped_late,
            c.stopped()
        );
        for rec in r.replans.iter().filter(|rec| rec.period_ms > 0.0) {
            println!(
                "  replan at {:>7.2} s: {:>8.1} ms of its {:.0} ms period{}",
                rec.start_s.unwrap_or(f64::NAN),
                rec.duration_ms,
                rec.period_ms,
                if rec.cut_short { " (cut short)" } else { "" }
            );
        }
    }
    if s.invalid_gains_rejected > 0 {
        println!("gain sets rejected: {}", s.invalid_gains_rejected);
    }
    if !s.faults.is_empty() {
        println!("faults: {}", s.faults.len());
    }
    for f in s.faults.iter().take(MAX_FAULT_LINES) {
        let tick = f.tick.map_or("-".into(), |t| t.to_string());
        let kind = serde_json::to_value(f.kind).unwrap_or_default();
        println!(
            "  tick {tick:>7}  {:<10} {:<11} {}",
            f.process.name(),
            kind.as_str().unwrap_or(""),
            f.detail
        );
    }
    if s.faults.len() > MAX_FAULT_LINES {
        println!(
            "  ... {} more in summary.json",
            s.faults.len() - MAX_FAULT_LINES
        );
    }
    if s.faults_unlisted > 0 {
        println!("  and {} more not listed anywhere", s.faults_unlisted);
    }
    if s.zero_input_ticks > 0 {
        println!(
            "plant held zero input for {} ticks (stale control)",
            s.zero_input_ticks
        );
    }
    for r in &s.recoveries {
        match r.resume_ms {
            Some(ms) => println!(
                "{} restarted: loop resumed {ms:.1} ms after it was ready",
                r.process
            ),
            None => println!(
                "{} restarted: the loop did not resume before the end",
                r.process
            ),
        }
    }
}

fn print_health(s: &RunSummary) {
    match s.estimate_error_final {
        Some(e) => println!("estimate error ‖x̂ − x‖ at the end: {e:.4}"),
        None => println!("estimate error at the end: unavailable"),
    }
    for p in s.processes.iter().filter(|p| p.exit_code != Some(0)) {
        let code = p.exit_code.map_or("null".into(), |c| c.to_string());
        println!("process {} (pid {}) exited with {code}", p.name, p.pid);
    }
    let mem: Vec<String> = s
        .memory
        .iter()
        .map(|m| {
            format!(
                "{} {}→{}",
                m.name,
                m.rss_start_kib.unwrap_or(0),
                m.rss_end_kib.unwrap_or(0)
            )
        })
        .collect();
    if !mem.is_empty() {
        println!("resident memory KiB (loop start→end): {}", mem.join(", "));
    }
}

fn print_record(s: &RunSummary) {
    let Some(r) = &s.record else { return };
    let total: u64 = r.samples.values().sum();
    let gaps: u64 = r.seq_gaps.values().sum();
    println!(
        "recorded {total} samples ({gaps} ticks missing from the recorded sequences) to {}",
        r.dir
    );
    if let Some(e) = &r.error {
        println!("recording stopped early: {e}");
    }
    match &s.mcap {
        Some(m) if m.error.is_none() => {
            let total: u64 = m.channels.values().sum();
            let n = m.channels.len();
            println!("MCAP: {} ({total} messages on {n} channels)", m.path);
        }
        Some(m) => println!("MCAP not written: {}", m.error.as_deref().unwrap_or("")),
        None => {}
    }
}

/// `<run dir>/run.mcap` from `<run dir>/record/`, or why not.
pub fn write_mcap(run_dir: &Path) -> obsloop::runtime::report::McapReport {
    use obsloop::runtime::mcap_export::export;
    use obsloop::runtime::replay::Recorded;
    let out = RunDir::new(run_dir).mcap();
    Recorded::load(run_dir)
        .and_then(|rec| export(&rec, &out))
        .unwrap_or_else(|e| obsloop::runtime::report::McapReport {
            error: Some(e.to_string()),
            ..Default::default()
        })
}
