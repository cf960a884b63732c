//! Replaying a recording (`obsloop replay`): the recorded inputs of the EKF (measurements) and
//! of the controller (estimates) go through the very tasks the processes ran
//! ([`EkfTask`], [`ControllerTask`], built by [`stages_at`] from the recording's scenario copy,
//! seed and period), and every output is compared bit for bit with the recorded one.
//!
//! Each stage is replayed on its own recorded input, so a divergence points at one stage. The
//! controller takes each gain set at the tick it was recorded in effect (the `gain_status`
//! board's `in_effect` entries, and the controller's own report of its swaps), so the gain
//! version of every control is checked too. A replay is exact only for a run whose EKF and
//! controller ran start to end as one instance each (no `--restart` of them).

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

use nalgebra::{DefaultAllocator, Dim};
use obsloop_core::error::Error;

use obsloop_core::dims::{Alloc, InputDim};
use obsloop_core::scenario::{Scenario, SizedScenario, WithDims, text_hash};

use crate::observe::report::{Detail, ProcessReport};
use crate::pipeline::runner::{At, Task};
use crate::pipeline::tasks::stages_at;
use crate::pipeline::tasks::{ControllerTask, EkfTask};
use crate::recording::record::{self, Payload, RecordMeta, topic_path};
use crate::run_dir::RunDir;
use crate::sys::clock::Mono;
use crate::wire::msg::{
    ControlMsg, EstimateMsg, GainOutcome, GainStatusMsg, GainsMsg, MAX_DIM, MeasurementMsg,
    StateMsg, Values,
};
use crate::wire::stage_topics::Process;
use crate::wire::topics::Topic;

/// Everything a recording holds, checked for consistency.
#[derive(Debug, Clone)]
pub struct Recorded {
    /// The run directory the recording is in.
    pub run_dir: PathBuf,
    /// `record/meta.json`.
    pub meta: RecordMeta,
    /// The run's scenario, parsed from `record/scenario.toml`.
    pub scenario: Scenario,
    /// `(receive time ns, sample)` of the `state` topic.
    pub states: Vec<(u64, StateMsg)>,
    /// The same of `measurement`.
    pub measurements: Vec<(u64, MeasurementMsg)>,
    /// The same of `estimate`.
    pub estimates: Vec<(u64, EstimateMsg)>,
    /// The same of `control`.
    pub controls: Vec<(u64, ControlMsg)>,
    /// The same of `gains`.
    pub gains: Vec<(u64, GainsMsg)>,
    /// The same of `gain_status`.
    pub statuses: Vec<(u64, GainStatusMsg)>,
    /// Topics whose file is not whole ([`record::Recording::not_whole`]), with the reason.
    pub incomplete: Vec<(Topic, String)>,
}

fn input_error(path: &Path, what: impl std::fmt::Display) -> Error {
    Error::Input(format!("{}: {what}", path.display()))
}

impl Recorded {
    /// Reads `<run_dir>/record/`.
    pub fn load(run_dir: &Path) -> Result<Self, Error> {
        let files = RunDir::new(run_dir);
        let dir = files.record();
        if !dir.is_dir() {
            return Err(input_error(
                &dir,
                "no recording here (run with `obsloop run --record`)",
            ));
        }
        let meta_path = files.record_meta();
        let meta_text =
            std::fs::read_to_string(&meta_path).map_err(|e| input_error(&meta_path, e))?;
        let meta: RecordMeta =
            serde_json::from_str(&meta_text).map_err(|e| input_error(&meta_path, e))?;
        let sc_path = files.record_scenario();
        let text = std::fs::read_to_string(&sc_path).map_err(|e| input_error(&sc_path, e))?;
        if text_hash(&text) != meta.scenario_hash {
            return Err(input_error(
                &sc_path,
                "its hash differs from meta.json's scenario_hash (edited after the run?)",
            ));
        }
        let scenario = Scenario::from_toml(&text, &sc_path.display().to_string())?;
        let mut incomplete = Vec::new();
        let t = &mut incomplete;
        Ok(Self {
            states: topic_file(&dir, &meta, t)?,
            measurements: topic_file(&dir, &meta, t)?,
            estimates: topic_file(&dir, &meta, t)?,
            controls: topic_file(&dir, &meta, t)?,
            gains: topic_file(&dir, &meta, t)?,
            statuses: topic_file(&dir, &meta, t)?,
            incomplete,
            run_dir: run_dir.to_path_buf(),
            meta,
            scenario,
        })
    }

    /// The gain swaps, `(version, tick of the first control computed with it)`: the recorded
    /// `in_effect` statuses, completed by the controller's report (`controller.json`) for any
    /// the recorder's polling missed (two outcomes within one poll).
    pub fn swaps(&self) -> BTreeMap<u64, u64> {
        let mut by_version: BTreeMap<u64, u64> = self
            .statuses
            .iter()
            .filter(|(_, s)| s.outcome() == Some(GainOutcome::InEffect))
            .map(|(_, s)| (s.version, s.tick))
            .collect();
        let report =
            std::fs::read_to_string(RunDir::new(&self.run_dir).report(Process::Controller))
                .ok()
                .and_then(|t| serde_json::from_str::<ProcessReport>(&t).ok());
        if let Some(Detail::Controller(c)) = report.map(|r| r.detail) {
            for s in c.gain_swaps {
                by_version.entry(s.version).or_insert(s.tick);
            }
        }
        by_version
    }
}

/// One topic's file, its header checked against the recording's metadata.
fn topic_file<T: Payload>(
    dir: &Path,
    meta: &RecordMeta,
    incomplete: &mut Vec<(Topic, String)>,
) -> Result<Vec<(u64, T)>, Error> {
    let topic = T::RECORDED;
    let path = topic_path(dir, topic);
    let r = record::read::<T>(&path)?;
    if r.header.scenario_hash != meta.scenario_hash || r.header.period_ns != meta.period_ns {
        return Err(input_error(
            &path,
            "recorded under another scenario or period than meta.json says",
        ));
    }
    if let Some(why) = r.not_whole() {
        incomplete.push((topic, why));
    }
    Ok(r.samples)
}

/// Where a replayed output first differs from the recorded one.
#[derive(Debug, Clone, PartialEq)]
pub struct Divergence {
    /// The plant tick.
    pub tick: u64,
    /// The output's topic (`estimate` or `control`).
    pub topic: Topic,
    /// The field that differs (`x_hat[1]`, `gain_version`, …).
    pub field: String,
    /// Its recorded value.
    pub recorded: String,
    /// Its replayed value.
    pub replayed: String,
}

impl std::fmt::Display for Divergence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "tick {}, topic {}, field {}: recorded {}, replayed {}",
            self.tick,
            self.topic.as_str(),
            self.field,
            self.recorded,
            self.replayed
        )
    }
}

/// What a replay found.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayReport {
    /// Estimates compared with the recorded ones.
    pub estimates_compared: u64,
    /// Controls compared with the recorded ones.
    pub controls_compared: u64,
    /// Recorded estimates with no recorded control (dropped stale by the controller).
    pub estimates_without_control: u64,
    /// `(version, tick)` of each gain set applied.
    pub swaps: Vec<(u64, u64)>,
    /// Outputs that differ from the recorded ones.
    pub divergences: u64,
    /// The earliest by tick (the estimate before the control of the same tick).
    pub first: Option<Divergence>,
}

impl ReplayReport {
    fn diverged(&mut self, d: Divergence) {
        self.divergences += 1;
        let key = |d: &Divergence| (d.tick, d.topic != Topic::Estimate);
        if self.first.as_ref().is_none_or(|f| key(&d) < key(f)) {
            self.first = Some(d);
        }
    }

    /// Compares two vectors bit for bit: length, then each used value.
    fn values(&mut self, tick: u64, topic: Topic, name: &str, rec: &Values, rep: &Values) {
        if rec.len != rep.len {
            return self.diverged(Divergence {
                tick,
                topic,
                field: format!("{name}.len"),
                recorded: rec.len.to_string(),
                replayed: rep.len.to_string(),
            });
        }
        for i in 0..(rec.len as usize).min(MAX_DIM) {
            let (a, b) = (rec.v[i], rep.v[i]);
            if a.to_bits() != b.to_bits() {
                return self.diverged(Divergence {
                    tick,
                    topic,
                    field: format!("{name}[{i}]"),
                    recorded: format!("{a:?} ({:#018x})", a.to_bits()),
                    replayed: format!("{b:?} ({:#018x})", b.to_bits()),
                });
            }
        }
    }

    /// Compares named scalars bit for bit.
    fn scalars(&mut self, tick: u64, topic: Topic, v: &[(&str, f64, f64)]) {
        if let Some(&(name, a, b)) = v.iter().find(|(_, a, b)| a.to_bits() != b.to_bits()) {
            self.diverged(Divergence {
                tick,
                topic,
                field: name.into(),
                recorded: format!("{a:?} ({:#018x})", a.to_bits()),
                replayed: format!("{b:?} ({:#018x})", b.to_bits()),
            });
        }
    }

    fn missing(&mut self, tick: u64, topic: Topic, what: &str) {
        self.diverged(Divergence {
            tick,
            topic,
            field: "(sample)".into(),
            recorded: what.into(),
            replayed: "an output".into(),
        });
    }
}

/// The loop position a replayed task sees (the EKF and controller tasks do not read it).
fn at_of(h: &crate::wire::msg::Header) -> At {
    At {
        k: h.seq,
        t_tick: Mono(h.t_tick_ns),
        now: Mono(h.t_pub_ns),
        stale: false,
    }
}

/// Replays the recording and compares every output (see the module doc).
pub fn replay(rec: &Recorded) -> Result<ReplayReport, Error> {
    rec.scenario.with_dims(Exact(rec))?
}

struct Exact<'a>(&'a Recorded);

impl WithDims for Exact<'_> {
    type Output = Result<ReplayReport, Error>;
    fn run<N: Dim, NU: InputDim, M: Dim>(self, f: &SizedScenario<N, NU, M>) -> Self::Output
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        let rec = self.0;
        let st = stages_at(f, rec.meta.seed, rec.meta.period_ns);
        let mut out = ReplayReport {
            estimates_compared: 0,
            controls_compared: 0,
            estimates_without_control: 0,
            swaps: Vec::new(),
            divergences: 0,
            first: None,
        };
        replay_ekf(rec, EkfTask::new(st.ekf, rec.meta.ticks), &mut out);
        replay_controller(
            rec,
            ControllerTask::new(st.controller, rec.meta.period_ns),
            &mut out,
        )?;
        Ok(out)
    }
}

/// Each recorded measurement through the EKF task; its estimate against the recorded one.
fn replay_ekf<N: Dim, NU: InputDim, M: Dim>(
    rec: &Recorded,
    mut ekf: EkfTask<N, NU, M>,
    out: &mut ReplayReport,
) where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let mut recorded: HashMap<u64, &EstimateMsg> = HashMap::new();
    for (_, e) in &rec.estimates {
        recorded.entry(e.h.seq).or_insert(e);
    }
    let mut fed = HashSet::new();
    for (_, m) in &rec.measurements {
        let mut est = EstimateMsg::default();
        ekf.process(m, &at_of(&m.h), &mut est);
        let tick = m.h.seq;
        fed.insert(tick);
        match recorded.get(&tick) {
            Some(r) => {
                out.estimates_compared += 1;
                out.values(tick, Topic::Estimate, "x_hat", &r.x_hat, &est.x_hat);
                out.values(tick, Topic::Estimate, "sigma", &r.sigma, &est.sigma);
                let index = [
                    ("obs_lambda_min", r.obs_lambda_min, est.obs_lambda_min),
                    (
                        "obs_lambda_min_rel",
                        r.obs_lambda_min_rel,
                        est.obs_lambda_min_rel,
                    ),
                    ("obs_cond", r.obs_cond, est.obs_cond),
                ];
                out.scalars(tick, Topic::Estimate, &index);
            }
            None => out.missing(tick, Topic::Estimate, "no estimate"),
        }
    }
    for (_, e) in rec
        .estimates
        .iter()
        .filter(|(_, e)| !fed.contains(&e.h.seq))
    {
        let tick = e.h.seq;
        out.missing(
            tick,
            Topic::Estimate,
            "an estimate of an unrecorded measurement",
        );
    }
}

/// Each recorded estimate that got a control through the controller task, gain sets taken at
/// the ticks they were in effect; its control against the recorded one.
fn replay_controller<N: Dim, NU: InputDim>(
    rec: &Recorded,
    mut ctl: ControllerTask<N, NU>,
    out: &mut ReplayReport,
) -> Result<(), Error>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    let mut recorded: HashMap<u64, &ControlMsg> = HashMap::new();
    for (_, c) in &rec.controls {
        recorded.entry(c.h.seq).or_insert(c);
    }
    let sets: HashMap<u64, &GainsMsg> = rec.gains.iter().map(|(_, g)| (g.version, g)).collect();
    let at_tick: BTreeMap<u64, u64> = rec.swaps().into_iter().map(|(v, t)| (t, v)).collect();
    for (_, e) in &rec.estimates {
        let tick = e.h.seq;
        let Some(r) = recorded.get(&tick) else {
            out.estimates_without_control += 1;
            continue;
        };
        if let Some(&v) = at_tick.get(&tick)
            && ctl.gain_version() != v
        {
            let g = sets.get(&v).ok_or_else(|| {
                let path = RunDir::new(&rec.run_dir).recorded(Topic::Gains);
                input_error(
                    &path,
                    format!("gain set v{v}, in effect at tick {tick}, is not in it"),
                )
            })?;
            ctl.on_gains(g);
            out.swaps.push((v, tick));
        }
        let mut u = ControlMsg::default();
        ctl.process(e, &at_of(&e.h), &mut u);
        out.controls_compared += 1;
        out.values(tick, Topic::Control, "u", &r.u, &u.u);
        if r.gain_version != u.gain_version {
            out.diverged(Divergence {
                tick,
                topic: Topic::Control,
                field: "gain_version".into(),
                recorded: r.gain_version.to_string(),
                replayed: u.gain_version.to_string(),
            });
        }
    }
    Ok(())
}

/// How the controls of a what-if replay differ from the recorded ones.
#[derive(Debug, Clone, PartialEq)]
pub struct WhatIf {
    /// Controls compared.
    pub controls: u64,
    /// Per input: (max |Δu|, RMS Δu).
    pub per_input: Vec<(f64, f64)>,
    /// Largest `|Δu|` over every input.
    pub max_abs: f64,
    /// RMS `Δu` over every input.
    pub rms: f64,
}

/// The recorded measurements through the EKF and the controller under `gains` (for the whole
/// run), each control against the recorded one of its tick. Open loop with respect to the plant:
/// the plant never saw these controls, so the EKF is fed the controls it actually applied.
pub fn what_if(rec: &Recorded, gains: &GainsMsg) -> Result<WhatIf, Error> {
    rec.scenario.with_dims(WhatIfRun(rec, gains))?
}

struct WhatIfRun<'a>(&'a Recorded, &'a GainsMsg);

impl WithDims for WhatIfRun<'_> {
    type Output = Result<WhatIf, Error>;
    fn run<N: Dim, NU: InputDim, M: Dim>(self, f: &SizedScenario<N, NU, M>) -> Self::Output
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        let WhatIfRun(rec, gains) = self;
        let st = stages_at(f, rec.meta.seed, rec.meta.period_ns);
        let mut ekf = EkfTask::new(st.ekf, rec.meta.ticks);
        let mut ctl = ControllerTask::new(st.controller, rec.meta.period_ns);
        let set = GainsMsg {
            version: 1,
            ..*gains
        };
        if let Some(st) = ctl.on_gains(&set)
            && st.outcome() == Some(GainOutcome::Rejected)
        {
            return Err(Error::Input(format!("--gains: {}", st.reason())));
        }
        let recorded: HashMap<u64, &ControlMsg> =
            rec.controls.iter().map(|(_, c)| (c.h.seq, c)).collect();
        let p = f.lqr.b.ncols();
        let (mut sq, mut max) = (vec![0.0; p], vec![0.0f64; p]);
        let mut controls = 0u64;
        for (_, m) in &rec.measurements {
            let mut est = EstimateMsg::default();
            ekf.process(m, &at_of(&m.h), &mut est);
            let Some(r) = recorded.get(&m.h.seq) else {
                continue;
            };
            let mut u = ControlMsg::default();
            ctl.process(&est, &at_of(&m.h), &mut u);
            controls += 1;
            for i in 0..p {
                let d = u.u.v[i] - r.u.v[i];
                sq[i] += d * d;
                max[i] = max[i].max(d.abs());
            }
        }
        let n = controls.max(1) as f64;
        Ok(WhatIf {
            controls,
            per_input: (0..p).map(|i| (max[i], (sq[i] / n).sqrt())).collect(),
            max_abs: max.iter().copied().fold(0.0, f64::max),
            rms: (sq.iter().sum::<f64>() / (n * p as f64)).sqrt(),
        })
    }
}
