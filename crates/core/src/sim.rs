//! The closed loop in one process: plant, noisy sensor, EKF and controller, stepped in the order
//! the real-time runtime uses.
//!
//! Tick `k` (time `t_k = k·T`, `T = ekf.sample_period`):
//! 1. the plant publishes `x_k` (advanced over `[k−1, k]` with `u_{k−1}`; `x_0` at tick 0),
//! 2. the sensor publishes `y_k = h(x_k) + v_k`,
//! 3. the EKF predicts with `u_{k−1}` and updates with `y_k`, publishing `x̂_k`,
//! 4. the controller publishes `u_k = u(x̂_k)` (or `u(x_k)` with the true state), held over
//!    `[k, k+1]`.
//!
//! [`Loop::tick`] is exactly these four `Stage::step` calls; nothing else happens in between.
//! [`Loop::tick_dropping`] loses the tick's measurement on its way to the EKF, as a lost sample
//! does in the runtime: neither the EKF nor the controller runs, the plant holds `u_{k−1}`, and
//! the EKF predicts through the gap at its next sample.

use nalgebra::{DefaultAllocator, Dim, OVector, U1};

use crate::dims::Alloc;
use serde::Serialize;

use crate::controller::{Controller, ENVELOPE_MARGIN, Envelope};
use crate::ekf::{Ekf, EkfInput, Estimate};
use crate::gains::Gains;
use crate::plant::{Discrete, Plant};
use crate::scenario::SizedScenario;
use crate::sensor::{Reading, Sensor};
use crate::stage::Stage;

/// Hand-tuned augmented gains for the `holonomic` scenario, `[k1, k2, k3, k4]` per input.
///
/// Only input 1 is augmented (`k1 = [2, 0]`): unequal `S_11 ≠ S_22` bends the path off the
/// bearing ray through `x0`, which is what makes the range observable (equal gains scale both
/// inputs alike and keep the state on the ray). `k4 = π/2` makes `S_11 = k1·e^{−k2/‖x‖}cos²(k3‖x‖)`
/// largest at the start; `k3 = 1.5` gives about one oscillation of `S` over `‖x‖ ∈ [0, 5.7]`.
/// With the paper's EKF settings the estimate error falls by more than 10³ over 10 s for every
/// seed tried, at a higher J than LQR's (`obsloop reproduce` reports both).
pub const HOLONOMIC_HAND_TUNED: [[f64; 2]; 4] = [
    [2.0, 0.0],
    [0.5, 0.5],
    [1.5, 0.0],
    [std::f64::consts::FRAC_PI_2, 0.0],
];

/// Offset between the sensor's and the plant's noise seeds, so the two streams are unrelated.
pub const PLANT_SEED_OFFSET: u64 = 0x005E_ED0F_91A7;

/// The four stages of a scenario, built the same way for the simulation and the runtime.
#[derive(Debug, Clone)]
pub struct Stages<N: Dim, NU: Dim, M: Dim>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// The plant `ẋ = Ax + Bu`, discretised, with its process noise.
    pub plant: Plant<N, NU>,
    /// The sensor `y = h(x) + v`.
    pub sensor: Sensor<N, M>,
    /// The EKF.
    pub ekf: Ekf<N, NU, M>,
    /// The controller of eq. `TV_opt_ctrl`.
    pub controller: Controller<N, NU>,
}

impl<N: Dim, NU: Dim, M: Dim> Stages<N, NU, M>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// The paper's settings from the scenario: period `ekf.sample_period`, `x̂0 =
    /// ekf.x_hat0_scale·x0 + ekf.x_hat0_offset`, `P0 = ekf.p0`, process noise `ekf.process_noise·I` in both the plant
    /// and the filter. The sensor draws from `seed`, the plant from `seed + PLANT_SEED_OFFSET`.
    pub fn new(
        s: &SizedScenario<N, NU, M>,
        gains: Gains<NU>,
        x0: OVector<f64, N>,
        seed: u64,
    ) -> Self {
        Self::at_period(s, gains, x0, seed, s.ekf.sample_period)
    }

    /// The same at another period (s): the real-time loop's `1 / rate_hz`.
    pub fn at_period(
        s: &SizedScenario<N, NU, M>,
        gains: Gains<NU>,
        x0: OVector<f64, N>,
        seed: u64,
        period: f64,
    ) -> Self {
        let disc = Discrete::new(&s.lqr.a, &s.lqr.b, s.ekf.process_noise, period);
        let offset =
            OVector::from_column_slice_generic(x0.shape_generic().0, U1, &s.ekf.x_hat0_offset);
        let x_hat0 = &x0 * s.ekf.x_hat0_scale + offset;
        let envelope = Envelope::around(&s.lqr, &[&x0, &x_hat0], ENVELOPE_MARGIN);
        Self {
            plant: Plant::with_noise(disc.clone(), x0, seed.wrapping_add(PLANT_SEED_OFFSET)),
            sensor: Sensor::new(s.model.clone(), s.noise_std.clone(), seed),
            ekf: Ekf::new(s.model.clone(), disc, &s.noise_std, x_hat0, s.p0.clone()),
            controller: Controller::new(s.lqr.clone(), gains).with_envelope(envelope),
        }
    }
}

/// The stages plus the messages between them.
#[derive(Debug, Clone)]
pub struct Loop<N: Dim, NU: Dim, M: Dim>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// The four stages.
    pub stages: Stages<N, NU, M>,
    /// Feed the controller the EKF estimate (`true`) or the true state.
    pub use_estimate: bool,
    /// The plant's state `x_k`.
    pub x: OVector<f64, N>,
    /// The sensor's reading `y_k`.
    pub reading: Reading<M>,
    /// The reading and `u_{k−1}` as the EKF receives them.
    pub ekf_input: EkfInput<NU, M>,
    /// The EKF's estimate `x̂_k`.
    pub estimate: Estimate<N, M>,
    /// The control of the last tick (`u_{k−1}` at the start of tick `k`; 0 before tick 0).
    pub u: OVector<f64, NU>,
    /// The next tick.
    pub k: u64,
}

impl<N: Dim, NU: Dim, M: Dim> Loop<N, NU, M>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// The loop with every message buffer allocated here, once.
    pub fn new(stages: Stages<N, NU, M>, use_estimate: bool) -> Self {
        let (n, p) = (stages.controller.lqr().n(), stages.controller.lqr().p());
        let m = stages.sensor.noise_std().shape_generic().0;
        Self {
            stages,
            use_estimate,
            x: OVector::zeros_generic(n, U1),
            reading: Reading::zeros(m),
            ekf_input: EkfInput::zeros(p, m),
            estimate: Estimate::zeros(n, m),
            u: OVector::zeros_generic(p, U1),
            k: 0,
        }
    }

    /// One tick: plant, sensor, EKF, controller (see the module doc).
    #[inline]
    pub fn tick(&mut self) {
        self.step(true);
    }

    /// One tick whose measurement never reaches the EKF (see the module doc).
    pub fn tick_dropping(&mut self) {
        self.step(false);
    }

    #[inline]
    fn step(&mut self, delivered: bool) {
        let st = &mut self.stages;
        st.plant.step(&self.u, &mut self.x);
        st.sensor.step(&self.x, &mut self.reading);
        self.k += 1;
        if !delivered {
            return;
        }
        self.ekf_input.seq = self.k - 1;
        self.ekf_input.y.copy_from(&self.reading.y);
        self.ekf_input.valid = self.reading.valid;
        self.ekf_input.u.copy_from(&self.u);
        st.ekf.step(&self.ekf_input, &mut self.estimate);
        let feedback = if self.use_estimate {
            &self.estimate.x_hat
        } else {
            &self.x
        };
        st.controller.step(feedback, &mut self.u);
    }
}

/// One run's settings beyond the scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct SimOptions {
    /// Seed of the sensor's noise (the plant's is offset by [`PLANT_SEED_OFFSET`]).
    pub seed: u64,
    /// Feed the controller the EKF estimate (`true`) or the true state.
    pub use_estimate: bool,
    /// Initial state (default: the scenario's `cost.x0`).
    pub x0: Option<Vec<f64>>,
    /// Horizon (default: the scenario's `cost.tf`).
    pub tf: Option<f64>,
    /// Ticks whose measurement is lost before the EKF (the EKF predicts through them).
    pub dropped: Vec<u64>,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            seed: 1,
            use_estimate: false,
            x0: None,
            tf: None,
            dropped: Vec::new(),
        }
    }
}

/// The figures of merit of one run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SimSummary {
    /// The scenario's name.
    pub scenario: String,
    /// The noise seed ([`SimOptions::seed`]).
    pub seed: u64,
    /// Whether the controller was fed the estimate.
    pub use_estimate: bool,
    /// Sample period `T`, in seconds.
    pub sample_period: f64,
    /// Samples recorded, `K + 1`.
    pub samples: usize,
    /// `‖x̂0 − x0‖`, the prior's error.
    pub estimate_error_initial: f64,
    /// `‖x̂ − x‖` at the last sample.
    pub estimate_error_final: f64,
    /// RMS of `‖x̂ − x‖` over the last 20 % of samples.
    pub estimate_error_rms_last20: f64,
    /// Fraction of (sample, state) pairs with `|x̂_i − x_i| ≤ 3σ_i`.
    pub inside_3sigma_fraction: f64,
    /// The true state at the last sample.
    pub state_final: Vec<f64>,
    /// `∫ l1 dt = ∫ (xᵀQx + uᵀRu) dt` over the run: `xᵀQx` by the trapezoid rule on the samples,
    /// `uᵀRu` summed exactly (`u` is held over each period).
    pub j: f64,
    /// EKF updates skipped ([`crate::ekf::Skip`]).
    pub skipped_updates: u64,
    /// Predict-only EKF steps through dropped measurements (`SimOptions::dropped`).
    pub gap_predictions: u64,
    /// Readings the sensor flagged invalid.
    pub invalid_readings: u64,
    /// Mean NIS over the updates that were applied (≈ m for a consistent filter).
    pub mean_nis: f64,
}

/// A run's time series (row `k` is sample `k`) and its summary.
#[derive(Debug, Clone, PartialEq)]
pub struct SimRun {
    /// Sample times `t_k = k·T`, in seconds.
    pub t: Vec<f64>,
    /// The true state `x_k`.
    pub x: Vec<Vec<f64>>,
    /// The EKF's estimate `x̂_k`.
    pub x_hat: Vec<Vec<f64>>,
    /// The EKF's standard deviations `σ_i = √P_ii`.
    pub sigma: Vec<Vec<f64>>,
    /// `u_k`, applied over `[t_k, t_{k+1}]`.
    pub u: Vec<Vec<f64>>,
    /// The reading `y_k`.
    pub y: Vec<Vec<f64>>,
    /// Whether the sensor could measure at sample `k`.
    pub y_valid: Vec<bool>,
    /// Normalised innovation squared of the update (0 if skipped).
    pub nis: Vec<f64>,
    /// Whether the EKF skipped the update.
    pub skipped: Vec<bool>,
    /// The run's figures of merit.
    pub summary: SimSummary,
}

impl SimRun {
    /// `‖x̂_k − x_k‖` per sample.
    pub fn estimate_error(&self) -> Vec<f64> {
        self.x
            .iter()
            .zip(&self.x_hat)
            .map(|(x, xh)| {
                x.iter()
                    .zip(xh)
                    .map(|(a, b)| (b - a).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .collect()
    }

    /// The time series as CSV: `t, x1.., x_hat1.., sigma1.., u1.., y1.., y_valid, nis, skipped`.
    pub fn write_csv(&self, w: &mut impl std::io::Write) -> std::io::Result<()> {
        let n = self.x.first().map_or(0, Vec::len);
        let p = self.u.first().map_or(0, Vec::len);
        let m = self.y.first().map_or(0, Vec::len);
        let mut head = vec!["t".to_string()];
        for (name, len) in [("x", n), ("x_hat", n), ("sigma", n), ("u", p), ("y", m)] {
            head.extend((1..=len).map(|i| format!("{name}{i}")));
        }
        head.extend(["y_valid", "nis", "skipped"].map(String::from));
        writeln!(w, "{}", head.join(","))?;
        for k in 0..self.t.len() {
            let mut row = vec![self.t[k].to_string()];
            for series in [&self.x, &self.x_hat, &self.sigma, &self.u, &self.y] {
                row.extend(series[k].iter().map(f64::to_string));
            }
            row.push(u8::from(self.y_valid[k]).to_string());
            row.push(self.nis[k].to_string());
            row.push(u8::from(self.skipped[k]).to_string());
            writeln!(w, "{}", row.join(","))?;
        }
        Ok(())
    }
}

/// Why a run could not start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// `x0` does not have `n` entries.
    #[error("x0: expected {expected} values, got {got}")]
    X0Length {
        /// The number of states `n`.
        expected: usize,
        /// The number of entries given.
        got: usize,
    },
    /// An entry of `x0` is not finite.
    #[error("x0[{index}] = {value} is not finite")]
    X0NonFinite {
        /// The entry's index.
        index: usize,
        /// Its value.
        value: f64,
    },
    /// The horizon `tf` is not finite and positive.
    #[error("tf = {0} must be finite and > 0")]
    Horizon(f64),
}

/// Runs the closed loop of scenario `s` with `gains` from `t = 0` to `tf` (samples `0..=K`,
/// `K = round(tf / T)`).
pub fn simulate<N: Dim, NU: Dim, M: Dim>(
    s: &SizedScenario<N, NU, M>,
    gains: Gains<NU>,
    opts: &SimOptions,
) -> Result<SimRun, SimError>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let x0 = initial_state(s, opts)?;
    let tf = horizon(s, opts)?;
    let period = s.ekf.sample_period;
    let steps = (tf / period).round().max(1.0) as usize;
    let samples = steps + 1;

    let mut lp = Loop::new(
        Stages::new(s, gains, x0.clone(), opts.seed),
        opts.use_estimate,
    );
    let prior_error = (lp.stages.ekf.x_hat() - x0).norm();
    let mut run = SimRun::empty(samples, summary_head(s, opts, samples, prior_error));
    for k in 0..samples {
        if opts.dropped.contains(&(k as u64)) {
            lp.tick_dropping();
        } else {
            lp.tick();
        }
        run.record(k as f64 * period, &lp);
    }
    summarise(&mut run, s, &lp);
    Ok(run)
}

/// `opts.x0` checked (length `N`, finite), or the scenario's `cost.x0`.
fn initial_state<N: Dim, NU: Dim, M: Dim>(
    s: &SizedScenario<N, NU, M>,
    opts: &SimOptions,
) -> Result<OVector<f64, N>, SimError>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let Some(v) = &opts.x0 else {
        return Ok(s.x0.clone());
    };
    let n = s.lqr.n();
    if v.len() != n.value() {
        return Err(SimError::X0Length {
            expected: n.value(),
            got: v.len(),
        });
    }
    if let Some((index, &value)) = v.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(SimError::X0NonFinite { index, value });
    }
    Ok(OVector::from_column_slice_generic(n, U1, v))
}

/// `opts.tf`, or the scenario's `cost.tf`; finite and positive.
fn horizon<N: Dim, NU: Dim, M: Dim>(
    s: &SizedScenario<N, NU, M>,
    opts: &SimOptions,
) -> Result<f64, SimError>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let tf = opts.tf.unwrap_or(s.cost.tf);
    if !(tf.is_finite() && tf > 0.0) {
        return Err(SimError::Horizon(tf));
    }
    Ok(tf)
}

/// The summary's settings, its statistics still zero (see [`summarise`]).
fn summary_head<N: Dim, NU: Dim, M: Dim>(
    s: &SizedScenario<N, NU, M>,
    opts: &SimOptions,
    samples: usize,
    prior_error: f64,
) -> SimSummary
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    SimSummary {
        scenario: s.name.clone(),
        seed: opts.seed,
        use_estimate: opts.use_estimate,
        sample_period: s.ekf.sample_period,
        samples,
        estimate_error_initial: prior_error,
        estimate_error_final: 0.0,
        estimate_error_rms_last20: 0.0,
        inside_3sigma_fraction: 0.0,
        state_final: Vec::new(),
        j: 0.0,
        skipped_updates: 0,
        gap_predictions: 0,
        invalid_readings: 0,
        mean_nis: 0.0,
    }
}

impl SimRun {
    /// No samples yet, room for `samples`.
    fn empty(samples: usize, summary: SimSummary) -> Self {
        Self {
            t: Vec::with_capacity(samples),
            x: Vec::with_capacity(samples),
            x_hat: Vec::with_capacity(samples),
            sigma: Vec::with_capacity(samples),
            u: Vec::with_capacity(samples),
            y: Vec::with_capacity(samples),
            y_valid: Vec::with_capacity(samples),
            nis: Vec::with_capacity(samples),
            skipped: Vec::with_capacity(samples),
            summary,
        }
    }

    /// Appends the loop's messages after a tick as the sample at `t`.
    fn record<N: Dim, NU: Dim, M: Dim>(&mut self, t: f64, lp: &Loop<N, NU, M>)
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        self.t.push(t);
        self.x.push(lp.x.as_slice().to_vec());
        self.x_hat.push(lp.estimate.x_hat.as_slice().to_vec());
        self.sigma.push(lp.estimate.sigma.as_slice().to_vec());
        self.u.push(lp.u.as_slice().to_vec());
        self.y.push(lp.reading.y.as_slice().to_vec());
        self.y_valid.push(lp.reading.valid);
        self.nis.push(lp.estimate.nis);
        self.skipped.push(lp.estimate.skipped);
    }
}

/// Fills the summary's statistics from the recorded samples and the stages' counters.
fn summarise<N: Dim, NU: Dim, M: Dim>(
    run: &mut SimRun,
    s: &SizedScenario<N, NU, M>,
    lp: &Loop<N, NU, M>,
) where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let samples = run.t.len();
    let err = run.estimate_error();
    let tail = (samples as f64 * 0.2).ceil().max(1.0) as usize;
    let tail_sq: f64 = err[samples - tail..].iter().map(|e| e * e).sum();
    let inside = inside_3sigma(run);
    let j = trapezoid_cost(run, s);
    let mean_nis = mean_applied_nis(run);
    let sm = &mut run.summary;
    sm.estimate_error_final = err[samples - 1];
    sm.estimate_error_rms_last20 = (tail_sq / tail as f64).sqrt();
    sm.inside_3sigma_fraction = inside as f64 / (samples * s.lqr.a.nrows()) as f64;
    sm.state_final = run.x[samples - 1].clone();
    sm.j = j;
    sm.skipped_updates = lp.stages.ekf.skipped_count();
    sm.gap_predictions = lp.stages.ekf.gap_predictions();
    sm.invalid_readings = lp.stages.sensor.invalid_count();
    sm.mean_nis = mean_nis;
}

/// The number of (sample, state) pairs with `|x̂_i − x_i| ≤ 3σ_i`.
fn inside_3sigma(run: &SimRun) -> usize {
    let mut inside = 0usize;
    for k in 0..run.t.len() {
        for i in 0..run.x[k].len() {
            if (run.x_hat[k][i] - run.x[k][i]).abs() <= 3.0 * run.sigma[k][i] {
                inside += 1;
            }
        }
    }
    inside
}

/// `∫ (xᵀQx + uᵀRu) dt`: `xᵀQx` by the trapezoid rule on the samples, `uᵀRu` exactly (`u_k` is
/// held over `[t_k, t_{k+1}]`).
fn trapezoid_cost<N: Dim, NU: Dim, M: Dim>(run: &SimRun, s: &SizedScenario<N, NU, M>) -> f64
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let period = s.ekf.sample_period;
    let (q, r) = (&s.lqr.q, &s.lqr.r);
    let (n, p) = (s.lqr.n(), s.lqr.p());
    let xqx = |v: &[f64]| {
        let x = OVector::from_column_slice_generic(n, U1, v);
        x.dot(&(q * &x))
    };
    let mut j = 0.0;
    for k in 0..run.t.len() - 1 {
        let u = OVector::from_column_slice_generic(p, U1, &run.u[k]);
        j += 0.5 * period * (xqx(&run.x[k]) + xqx(&run.x[k + 1])) + period * u.dot(&(r * &u));
    }
    j
}

/// Mean NIS over the samples whose update was applied (0 if none was).
fn mean_applied_nis(run: &SimRun) -> f64 {
    let applied: Vec<f64> = run
        .nis
        .iter()
        .zip(&run.skipped)
        .filter(|(_, s)| !**s)
        .map(|(v, _)| *v)
        .collect();
    if applied.is_empty() {
        0.0
    } else {
        applied.iter().sum::<f64>() / applied.len() as f64
    }
}
