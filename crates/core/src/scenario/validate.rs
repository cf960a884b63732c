//! Checks of every shape and value of a scenario as read, one function per table, each naming
//! the field at fault. The checks run in file order, so the first error reported is the first
//! fault in the file.

use std::f64::consts::FRAC_PI_2;

use nalgebra::DMatrix;

use super::raw::{
    MEASUREMENT_KINDS, ModeName, RawCost, RawEkf, RawMeasurement, RawOptimiser, RawRuntime,
    RawSampledSet, RawScenario, RawSystem, RawX0Set,
};
use crate::process::Process;

use super::{
    CostSettings, EkfSettings, MeasurementSpec, OptimiserMode, OptimiserSettings, Receding,
    RuntimeSettings, Scenario, ScenarioError, WaitStrategy, validate_rate,
};
use crate::choices::Aggregate;
use crate::dims::MAX_X0_SET;
use crate::gains::{GAIN_NAMES, GainError, Gains, GainsTable};
use crate::system::LinearSystem;

pub(super) fn scenario(raw: RawScenario) -> Result<Scenario, ScenarioError> {
    let system = system(&raw.system)?;
    let (n, p) = (system.n(), system.p());
    let (measurement, noise_std) = measurement(raw.measurement, n)?;
    supported(n, p, noise_std.len())?;
    gains(&raw.gains, p)?;
    let cost = cost(&raw.cost, n)?;
    let sc = Scenario {
        name: raw.name,
        measurement,
        noise_std,
        gains: raw.gains,
        optimiser: optimiser(&raw.optimiser, p, &raw.cost)?,
        cost,
        ekf: ekf(&raw.ekf, n)?,
        runtime: runtime(&raw.runtime)?,
        system,
    };
    // Solving eq. `CARE` here makes a non-stabilisable system or an indefinite Q/R a load error.
    sc.system.solve_care()?;
    Ok(sc)
}

/// `[system]`: `a` is n×n with n ≥ 1, `b` n×p with p ≥ 1, `q` n×n, `r` p×p.
fn system(s: &RawSystem) -> Result<LinearSystem, ScenarioError> {
    let n = s.a.len();
    if n == 0 {
        return Err(ScenarioError::field(
            "system.a",
            "must have at least one row",
        ));
    }
    let a = matrix("system.a", &s.a, (n, n))?;
    let p = s.b.first().map_or(0, Vec::len);
    if p == 0 {
        return Err(ScenarioError::field(
            "system.b",
            format!("expected an {n}xp matrix with p >= 1 inputs"),
        ));
    }
    let b = matrix("system.b", &s.b, (n, p))?;
    let q = matrix("system.q", &s.q, (n, n))?;
    let r = matrix("system.r", &s.r, (p, p))?;
    Ok(LinearSystem { a, b, q, r })
}

/// `[measurement]` for `n` states: the model and `noise_std`, whose length is the output count.
fn measurement(
    raw: RawMeasurement,
    n: usize,
) -> Result<(MeasurementSpec, Vec<f64>), ScenarioError> {
    use RawMeasurement as R;
    let spec = match &raw {
        R::Ratio {
            num,
            den,
            noise_std,
        } => ratio(num, den, outputs(noise_std)?, n)?,
        R::Bearing {
            beacons: b,
            noise_std,
        } => {
            let (beacons, dim) = beacons(b, outputs(noise_std)?, n)?;
            if n < 2 {
                return Err(ScenarioError::field(
                    "measurement.kind",
                    "bearing needs a planar position x[0..2]: at least 2 states",
                ));
            }
            MeasurementSpec::Bearing { beacons, dim }
        }
        R::Range {
            beacons: b,
            noise_std,
        } => {
            let (beacons, dim) = beacons(b, outputs(noise_std)?, n)?;
            MeasurementSpec::Range { beacons, dim }
        }
        R::Linear { c, noise_std } => MeasurementSpec::Linear {
            c: output_matrix(matrix("measurement.c", c, (outputs(noise_std)?, n))?)?,
        },
        R::Unknown => {
            return Err(ScenarioError::field(
                "measurement.kind",
                format!("unknown kind: expected {MEASUREMENT_KINDS}"),
            ));
        }
    };
    Ok((spec, raw.into_noise_std()))
}

/// The range of `measurement.noise_std` and of `measurement.c`'s entries: outside it `σ²`, `R⁻¹`
/// or `HPHᵀ` leave the doubles (an `R` of 0 or ∞), and the EKF would refuse every update (a
/// singular or non-finite posterior).
pub const OUTPUT_SCALE_RANGE: [f64; 2] = [1e-150, 1e150];

/// `measurement.noise_std`: one finite standard deviation per output, inside
/// [`OUTPUT_SCALE_RANGE`]; the output count.
fn outputs(noise_std: &[f64]) -> Result<usize, ScenarioError> {
    if noise_std.is_empty() {
        return Err(ScenarioError::field(
            "measurement.noise_std",
            "needs one value per output (at least one)",
        ));
    }
    let [lo, hi] = OUTPUT_SCALE_RANGE;
    for (j, v) in noise_std.iter().enumerate() {
        let field = format!("measurement.noise_std[{j}]");
        let v = finite_positive(&field, *v)?;
        if !(lo..=hi).contains(&v) {
            return Err(ScenarioError::field(
                field,
                format!(
                    "{v:e} is outside [{lo:e}, {hi:e}]: its square (the EKF's R) would leave the \
                     floating-point range and every update would be refused"
                ),
            ));
        }
    }
    Ok(noise_std.len())
}

/// `measurement.c`: every entry at most [`OUTPUT_SCALE_RANGE`]'s upper end in size, so `HPHᵀ`
/// stays finite.
fn output_matrix(c: DMatrix<f64>) -> Result<DMatrix<f64>, ScenarioError> {
    let hi = OUTPUT_SCALE_RANGE[1];
    match c.iter().position(|v| v.abs() > hi) {
        Some(k) => Err(ScenarioError::field(
            format!("measurement.c[{}][{}]", k % c.nrows(), k / c.nrows()),
            format!(
                "{:e} exceeds {hi:e} in size: HPHᵀ would overflow and every update would be \
                 refused",
                c[k]
            ),
        )),
        None => Ok(c),
    }
}

/// `kind = "ratio"`: `y_j = x[num_j] / x[den_j]`, `m` outputs of `n` states.
fn ratio(
    num: &[usize],
    den: &[usize],
    m: usize,
    n: usize,
) -> Result<MeasurementSpec, ScenarioError> {
    for (field, idx) in [("measurement.num", num), ("measurement.den", den)] {
        if idx.len() != m {
            return Err(ScenarioError::field(
                field,
                format!(
                    "expected {m} indices (one per output, as measurement.noise_std), got {}",
                    idx.len()
                ),
            ));
        }
        if let Some((j, i)) = idx.iter().enumerate().find(|(_, i)| **i >= n) {
            return Err(ScenarioError::field(
                format!("{field}[{j}]"),
                format!("state index {i} out of range: the system has {n} states (0-based)"),
            ));
        }
    }
    if let Some(j) = (0..m).find(|&j| num[j] == den[j]) {
        return Err(ScenarioError::field(
            format!("measurement.num[{j}]"),
            "equals measurement.den: x/x is constant",
        ));
    }
    Ok(MeasurementSpec::Ratio {
        num: num.to_vec(),
        den: den.to_vec(),
    })
}

/// `measurement.beacons` of kinds bearing and range: one 2-D or 3-D position per output.
fn beacons(rows: &[Vec<f64>], m: usize, n: usize) -> Result<(Vec<[f64; 3]>, usize), ScenarioError> {
    let field = "measurement.beacons";
    if rows.is_empty() {
        return Err(ScenarioError::field(field, "needs at least one beacon"));
    }
    let dim = rows[0].len();
    if !(dim == 2 || dim == 3) || rows.iter().any(|r| r.len() != dim) {
        return Err(ScenarioError::field(
            field,
            "every beacon must be [x, y] or every beacon [x, y, z]",
        ));
    }
    if dim > n {
        return Err(ScenarioError::field(
            field,
            format!("{dim}-D beacons need at least {dim} states, the system has {n}"),
        ));
    }
    if rows.len() != m {
        return Err(ScenarioError::field(
            field,
            format!(
                "{} beacons but measurement.noise_std has {m} outputs: one output per beacon",
                rows.len()
            ),
        ));
    }
    let mut out = Vec::with_capacity(m);
    for (j, r) in rows.iter().enumerate() {
        let mut b = [0.0; 3];
        for (d, v) in r.iter().enumerate() {
            if !v.is_finite() {
                return Err(ScenarioError::field(
                    format!("{field}[{j}][{d}]"),
                    format!("{v} is not finite"),
                ));
            }
            b[d] = *v;
        }
        out.push(b);
    }
    Ok((out, dim))
}

/// `(n, p, m)` must be within [`crate::dims::LIMITS`]; the error names the field that sets the
/// size and the limit.
fn supported(n: usize, p: usize, m: usize) -> Result<(), ScenarioError> {
    match crate::dims::exceeded(&crate::dims::LIMITS, n, p, m) {
        None => Ok(()),
        Some((field, message)) => Err(ScenarioError::field(field, message)),
    }
}

/// `[gains]` (and `optimiser.start`): one value of each gain per input, each in its range.
fn gains(t: &GainsTable, p: usize) -> Result<(), ScenarioError> {
    let lists = [&t.k1, &t.k2, &t.k3, &t.k4];
    for (j, l) in lists.iter().enumerate() {
        if l.len() != p {
            return Err(GainError::Length {
                name: GAIN_NAMES[j],
                expected: p,
                got: l.len(),
            }
            .into());
        }
    }
    // Validate through the one real validator, at whatever size `p` is.
    Gains::from_table_at(nalgebra::Dyn(p), t)?;
    Ok(())
}

/// `[cost]`: `x0` has `n` values, not all zero; `eps`, `tf` > 0; `alpha`, `w` ≥ 0; `x0_set` as
/// [`x0_set`] checks it; `aggregate` only with `x0_set`.
fn cost(c: &RawCost, n: usize) -> Result<CostSettings, ScenarioError> {
    list("cost.x0", &c.x0, n)?;
    let x0_set = match &c.x0_set {
        Some(raw) => Some(x0_set("cost.x0_set", raw, n, &c.x0)?),
        None => None,
    };
    let aggregate = match (&c.aggregate, &x0_set) {
        (Some(_), None) => {
            return Err(ScenarioError::field(
                "cost.aggregate",
                "only used with cost.x0_set (a set of initial states)",
            ));
        }
        (a, _) => aggregate("cost.aggregate", a.as_deref())?,
    };
    let cost = CostSettings {
        x0_set,
        aggregate,
        x0: c.x0.clone(),
        eps: finite_positive("cost.eps", c.eps)?,
        tf: finite_positive("cost.tf", c.tf)?,
        alpha: finite_nonneg("cost.alpha", c.alpha)?,
        w: finite_nonneg("cost.w", c.w)?,
        objective: c.objective.unwrap_or_default(),
    };
    if c.x0.iter().all(|v| *v == 0.0) {
        return Err(ScenarioError::field(
            "cost.x0",
            "must not be the origin: the Gramian and the cost are trivial there",
        ));
    }
    Ok(cost)
}

/// `aggregate` (named `field` in errors): `"mean"` when not given.
pub(super) fn aggregate(field: &str, a: Option<&str>) -> Result<Aggregate, ScenarioError> {
    a.map_or(Ok(Aggregate::Mean), |a| {
        a.parse().map_err(|e| ScenarioError::field(field, e))
    })
}

/// An initial-state set (named `field` in errors) for `n` states: a list of at least one state,
/// or `count` samples of a box (`lo ≤ hi`) or a ball (`center`, default `x0`, and `radius` > 0);
/// at most [`MAX_X0_SET`] states, every one of length `n`, finite and not the origin.
pub(super) fn x0_set(
    field: &str,
    raw: &RawX0Set,
    n: usize,
    x0: &[f64],
) -> Result<Vec<Vec<f64>>, ScenarioError> {
    let states = match raw {
        RawX0Set::List(states) => {
            if states.is_empty() {
                return Err(ScenarioError::field(field, "needs at least one state"));
            }
            states.clone()
        }
        RawX0Set::Sampled(s) => sampled_set(field, s, n, x0)?,
    };
    if states.len() > MAX_X0_SET {
        return Err(ScenarioError::field(
            field,
            format!("{} states exceed the limit of {MAX_X0_SET}", states.len()),
        ));
    }
    for (i, x) in states.iter().enumerate() {
        let f = format!("{field}[{i}]");
        list(&f, x, n)?;
        if x.iter().all(|v| *v == 0.0) {
            return Err(ScenarioError::field(
                f,
                "must not be the origin: the Gramian and the cost are trivial there",
            ));
        }
    }
    Ok(states)
}

/// The table form of an initial-state set, sampled.
fn sampled_set(
    field: &str,
    s: &RawSampledSet,
    n: usize,
    x0: &[f64],
) -> Result<Vec<Vec<f64>>, ScenarioError> {
    let count = match s.count {
        Some(c) if c >= 1 && c as u64 <= MAX_X0_SET as u64 => c as usize,
        Some(c) => {
            return Err(ScenarioError::field(
                format!("{field}.count"),
                format!("must be in [1, {MAX_X0_SET}], got {c}"),
            ));
        }
        None => {
            return Err(ScenarioError::field(
                format!("{field}.count"),
                "missing: how many states to sample",
            ));
        }
    };
    let seed = s.seed.unwrap_or(0);
    let refuse = |key: &str, kind: &str| {
        Err(ScenarioError::field(
            format!("{field}.{key}"),
            format!("not a field of kind = \"{kind}\""),
        ))
    };
    let need = |key: &str, v: &Option<Vec<f64>>| -> Result<Vec<f64>, ScenarioError> {
        let f = format!("{field}.{key}");
        let v = v
            .clone()
            .ok_or_else(|| ScenarioError::field(&f, "missing"))?;
        list(&f, &v, n)?;
        Ok(v)
    };
    match s.kind.as_str() {
        "box" => {
            if s.center.is_some() {
                return refuse("center", "box");
            }
            if s.radius.is_some() {
                return refuse("radius", "box");
            }
            let (lo, hi) = (need("lo", &s.lo)?, need("hi", &s.hi)?);
            if let Some(i) = (0..n).find(|&i| lo[i] > hi[i]) {
                return Err(ScenarioError::field(
                    format!("{field}.lo[{i}]"),
                    format!("{} exceeds hi[{i}] = {}", lo[i], hi[i]),
                ));
            }
            Ok(crate::rng::sample_box(&lo, &hi, count, seed))
        }
        "ball" => {
            if s.lo.is_some() {
                return refuse("lo", "ball");
            }
            if s.hi.is_some() {
                return refuse("hi", "ball");
            }
            let center = match &s.center {
                Some(_) => need("center", &s.center)?,
                None => x0.to_vec(),
            };
            let radius = match s.radius {
                Some(r) => finite_positive(&format!("{field}.radius"), r)?,
                None => {
                    return Err(ScenarioError::field(format!("{field}.radius"), "missing"));
                }
            };
            Ok(crate::rng::sample_ball(&center, radius, count, seed))
        }
        other => Err(ScenarioError::field(
            format!("{field}.kind"),
            format!("unknown kind `{other}`: expected \"box\" or \"ball\""),
        )),
    }
}

/// `[optimiser]` for `p` inputs: bounds inside each gain's valid range, a valid start, and the
/// mode (`tf`: `cost.tf`, the default horizon).
fn optimiser(o: &RawOptimiser, p: usize, c: &RawCost) -> Result<OptimiserSettings, ScenarioError> {
    let mut bounds = [[0.0, 1.0], [0.5, 20.0], [-5.0, 5.0], [0.0, FRAC_PI_2]];
    let given = [o.k1_bounds, o.k2_bounds, o.k3_bounds, o.k4_bounds];
    let legal = [
        [0.0, f64::INFINITY],
        [0.0, f64::INFINITY],
        [f64::NEG_INFINITY, f64::INFINITY],
        [0.0, FRAC_PI_2],
    ];
    for j in 0..4 {
        let Some([lo, hi]) = given[j] else { continue };
        let field = format!("optimiser.{}_bounds", GAIN_NAMES[j]);
        if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
            return Err(ScenarioError::field(
                field,
                format!("expected [lo, hi] with finite lo <= hi, got [{lo}, {hi}]"),
            ));
        }
        let [min, max] = legal[j];
        if lo < min || hi > max {
            return Err(ScenarioError::field(
                field,
                format!(
                    "[{lo}, {hi}] leaves the valid range [{min}, {max}] of {}",
                    GAIN_NAMES[j]
                ),
            ));
        }
        bounds[j] = [lo, hi];
    }
    let start = match &o.start {
        Some(t) => {
            gains(t, p).map_err(|e| match e {
                ScenarioError::Field { field, message } => ScenarioError::field(
                    field.replacen("gains", "optimiser.start", 1),
                    message.replacen("gains", "optimiser.start", 1),
                ),
                other => other,
            })?;
            t.clone()
        }
        None => default_start(p),
    };
    Ok(OptimiserSettings {
        bounds,
        start,
        restarts: o.restarts.unwrap_or(3),
        max_iterations: o.max_iterations.unwrap_or(100),
        gradient: o.gradient.unwrap_or_default(),
        mode: mode(o, c)?,
    })
}

/// `optimiser.mode` and its settings: `replan_period` and `horizon` finite and > 0, `margin` in
/// `[0, 1)`, `stop_sigmas` ≥ 0, `stop_index` > 0 (infinite allowed); given with
/// `mode = "once"`, they would be silently unused, so they are refused. Receding mode needs
/// `cost.objective` written out: the trace objective (the default) rewards the Gramian's
/// largest directions, which a replan can buy by exciting a direction already seen, and it is
/// the one objective whose value is not invariant (up to a constant) to the state's scale.
fn mode(o: &RawOptimiser, c: &RawCost) -> Result<OptimiserMode, ScenarioError> {
    let given = [
        ("optimiser.replan_period", o.replan_period),
        ("optimiser.horizon", o.horizon),
        ("optimiser.margin", o.margin),
        ("optimiser.stop_sigmas", o.stop_sigmas),
        ("optimiser.stop_index", o.stop_index),
    ];
    if o.mode.unwrap_or_default() == ModeName::Once {
        return match given.iter().find(|(_, v)| v.is_some()) {
            Some((field, _)) => Err(ScenarioError::field(
                *field,
                "only used with optimiser.mode = \"receding\"",
            )),
            None => Ok(OptimiserMode::Once),
        };
    }
    if c.objective.is_none() {
        return Err(ScenarioError::field(
            "cost.objective",
            "optimiser.mode = \"receding\" needs it written out: the default trace objective \
             rewards the Gramian's largest directions, which a replan can raise by exciting a \
             direction already seen; write objective = \"log_det\" (or \"trace\" to keep it)",
        ));
    }
    let replan_period = o.replan_period.unwrap_or(Receding::DEFAULT_REPLAN_PERIOD);
    let margin = o.margin.unwrap_or(Receding::DEFAULT_MARGIN);
    if !(0.0..1.0).contains(&margin) {
        return Err(ScenarioError::field(
            "optimiser.margin",
            format!("must be a relative improvement in [0, 1), got {margin}"),
        ));
    }
    Ok(OptimiserMode::Receding(Receding {
        replan_period: finite_positive("optimiser.replan_period", replan_period)?,
        horizon: finite_positive("optimiser.horizon", o.horizon.unwrap_or(c.tf))?,
        margin,
        stop_sigmas: finite_nonneg(
            "optimiser.stop_sigmas",
            o.stop_sigmas.unwrap_or(Receding::DEFAULT_STOP_SIGMAS),
        )?,
        stop_index: stop_index(o.stop_index)?,
    }))
}

/// `optimiser.stop_index`: > 0, infinite (never stop) by default.
fn stop_index(v: Option<f64>) -> Result<f64, ScenarioError> {
    match v {
        None => Ok(Receding::DEFAULT_STOP_INDEX),
        Some(v) if v > 0.0 => Ok(v),
        Some(v) => Err(ScenarioError::field(
            "optimiser.stop_index",
            format!("must be > 0 (a scale-free λ_min), got {v}"),
        )),
    }
}

/// A start for the optimiser that breaks the symmetry between inputs (identical gains on every
/// input keep `holonomic` on the unobservable ray through `x0`).
fn default_start(p: usize) -> GainsTable {
    GainsTable {
        k1: (0..p).map(|i| 0.5 / (1.0 + 4.0 * i as f64)).collect(),
        k2: vec![1.0; p],
        k3: vec![1.0; p],
        k4: vec![0.5; p],
    }
}

/// `[ekf]` for `n` states: `p0` symmetric positive definite, the rest finite (and signed right).
fn ekf(e: &RawEkf, n: usize) -> Result<EkfSettings, ScenarioError> {
    let p0 = match &e.p0 {
        Some(rows) => matrix("ekf.p0", rows, (n, n))?,
        None => DMatrix::identity(n, n),
    };
    if p0.clone().cholesky().is_none()
        || (&p0 - p0.transpose()).abs().max() > 1e-12 * p0.abs().max()
    {
        return Err(ScenarioError::field(
            "ekf.p0",
            "must be symmetric positive definite",
        ));
    }
    let sample_period = finite_positive("ekf.sample_period", e.sample_period.unwrap_or(0.05))?;
    let x_hat0_scale = e.x_hat0_scale.unwrap_or(1.25);
    if !x_hat0_scale.is_finite() {
        return Err(ScenarioError::field(
            "ekf.x_hat0_scale",
            format!("{x_hat0_scale} is not finite"),
        ));
    }
    let x_hat0_offset = e.x_hat0_offset.clone().unwrap_or_else(|| vec![0.0; n]);
    list("ekf.x_hat0_offset", &x_hat0_offset, n)?;
    Ok(EkfSettings {
        sample_period,
        p0,
        x_hat0_scale,
        x_hat0_offset,
        process_noise: finite_nonneg("ekf.process_noise", e.process_noise.unwrap_or(0.0))?,
    })
}

/// `[runtime]`: a rate the loop can keep, a positive duration, `stale_after` ≥ 1.
fn runtime(rt: &RawRuntime) -> Result<RuntimeSettings, ScenarioError> {
    let rate_hz = rt.rate_hz.unwrap_or(1000.0);
    validate_rate("runtime.rate_hz", rate_hz)?;
    let stale_after = rt.stale_after.unwrap_or(3);
    if stale_after == 0 {
        return Err(ScenarioError::field(
            "runtime.stale_after",
            "must be at least 1 period",
        ));
    }
    Ok(RuntimeSettings {
        rate_hz,
        duration_s: crate::dims::check_seconds(rt.duration_s.unwrap_or(10.0), false)
            .map_err(|e| ScenarioError::field("runtime.duration_s", e))?,
        stale_after,
        wait: rt.wait.unwrap_or(WaitStrategy::Hybrid),
        external: external_roles(
            "runtime.external",
            rt.external.as_deref().unwrap_or_default(),
        )?,
        record: rt.record.unwrap_or(false),
    })
}

/// `runtime.external` (or the option `field`): distinct loop stages, by name.
pub fn external_roles(field: &str, names: &[String]) -> Result<Vec<Process>, ScenarioError> {
    let mut roles = Vec::new();
    for (i, name) in names.iter().enumerate() {
        let field = format!("{field}[{i}]");
        let p: Process = name.parse().map_err(|e| ScenarioError::field(&field, e))?;
        if !p.is_loop_stage() {
            return Err(ScenarioError::field(
                field,
                format!("`{p}` is not a loop stage: one of plant, sensor, ekf, controller"),
            ));
        }
        if roles.contains(&p) {
            return Err(ScenarioError::field(
                field,
                format!("`{p}` is listed twice"),
            ));
        }
        roles.push(p);
    }
    Ok(roles)
}

// ---------------------------------------------------------------------------------------------
// Field checks shared by the tables.

fn matrix(
    field: &str,
    rows: &[Vec<f64>],
    shape: (usize, usize),
) -> Result<DMatrix<f64>, ScenarioError> {
    let (nr, nc) = shape;
    let got: Vec<usize> = rows.iter().map(Vec::len).collect();
    if rows.len() != nr || got.iter().any(|&c| c != nc) {
        return Err(ScenarioError::field(
            field,
            format!(
                "expected a {nr}x{nc} matrix (a list of {nr} rows of {nc} numbers), got {} rows of lengths {got:?}",
                rows.len()
            ),
        ));
    }
    for (i, row) in rows.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            if !v.is_finite() {
                return Err(ScenarioError::field(
                    format!("{field}[{i}][{j}]"),
                    format!("{v} is not finite"),
                ));
            }
        }
    }
    Ok(DMatrix::from_fn(nr, nc, |i, j| rows[i][j]))
}

fn finite_positive(field: &str, v: f64) -> Result<f64, ScenarioError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(ScenarioError::field(
            field,
            format!("must be a finite number > 0, got {v}"),
        ))
    }
}

fn finite_nonneg(field: &str, v: f64) -> Result<f64, ScenarioError> {
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(ScenarioError::field(
            field,
            format!("must be a finite number >= 0, got {v}"),
        ))
    }
}

fn list(field: &str, v: &[f64], len: usize) -> Result<(), ScenarioError> {
    if v.len() != len {
        return Err(ScenarioError::field(
            field,
            format!("expected {len} values, got {}", v.len()),
        ));
    }
    if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        return Err(ScenarioError::field(
            format!("{field}[{i}]"),
            format!("{x} is not finite"),
        ));
    }
    Ok(())
}
