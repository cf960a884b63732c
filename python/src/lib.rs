//! `obsloop._obsloop`: the compiled half of the `obsloop` Python package.
//!
//! Every function here converts its Python arguments, calls the same library function as the
//! command line (`obsloop_core::report` for `evaluate` and `optimise`, `obsloop_core::sim::simulate`, the
//! CARE solver) with the GIL released, and converts the result. No mathematics lives here, so the
//! package's numbers are the command's numbers bit for bit. Errors in the input are `ValueError`s
//! with the command's messages; failures while computing (an integration that cannot go on) are
//! `RuntimeError`s.

use nalgebra::{DMatrix, DefaultAllocator, Dim};
use numpy::ndarray::{Array1, Array2};
use numpy::{AllowTypeChange, Complex64, IntoPyArray, PyArrayLike2};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use serde_json::Value;

use obsloop_core::Error;
use obsloop_core::cost::{Objective, scenario_evaluator};
use obsloop_core::dims::{Alloc, InputDim};
use obsloop_core::gains::{GAIN_NAMES, GainsTable};
use obsloop_core::optimiser::SolverKind;
use obsloop_core::report::{self, OptimiseRequest};
use obsloop_core::scenario::{self as sc, SizedScenario, WithDims};
use obsloop_core::sim::{SimOptions, SimRun};

fn py_err(e: Error) -> PyErr {
    match e {
        Error::Input(m) => PyValueError::new_err(m),
        Error::Failed(m) => PyRuntimeError::new_err(m),
    }
}

fn value_error(m: impl Into<String>) -> PyErr {
    PyValueError::new_err(m.into())
}

// ---------------------------------------------------------------------------------------------
// JSON results to Python: the command's JSON object becomes a dict with the same keys, lists of
// numbers become numpy arrays (a list of equally long rows a 2-D one).

fn all_floats(a: &[Value]) -> bool {
    !a.is_empty() && a.iter().all(Value::is_f64)
}

fn floats(a: &[Value]) -> Vec<f64> {
    a.iter().map(|v| v.as_f64().unwrap_or(f64::NAN)).collect()
}

fn to_py<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        Value::Null => py.None().into_bound(py),
        Value::Bool(b) => b.into_pyobject(py)?.to_owned().into_any(),
        Value::Number(n) => match (n.as_u64(), n.as_i64()) {
            (Some(u), _) => u.into_pyobject(py)?.into_any(),
            (None, Some(i)) => i.into_pyobject(py)?.into_any(),
            // A float, or an integer beyond i64/u64 (serde_json gives it as f64).
            _ => n.as_f64().unwrap_or(f64::NAN).into_pyobject(py)?.into_any(),
        },
        Value::String(s) => s.into_pyobject(py)?.into_any(),
        Value::Array(a) if all_floats(a) => Array1::from(floats(a)).into_pyarray(py).into_any(),
        Value::Array(a) => {
            let rows: Option<Vec<&Vec<Value>>> = a
                .iter()
                .map(|r| r.as_array().filter(|r| all_floats(r)))
                .collect();
            match rows {
                Some(rows) if !rows.is_empty() && rows.iter().all(|r| r.len() == rows[0].len()) => {
                    let (nr, nc) = (rows.len(), rows[0].len());
                    let flat: Vec<f64> = rows.iter().flat_map(|r| floats(r)).collect();
                    Array2::from_shape_vec((nr, nc), flat)
                        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?
                        .into_pyarray(py)
                        .into_any()
                }
                // Strings, objects, or numbers with nulls (non-finite values): a list as in the
                // JSON, so nothing is invented for a null.
                _ => {
                    let items = a
                        .iter()
                        .map(|x| to_py(py, x))
                        .collect::<PyResult<Vec<_>>>()?;
                    PyList::new(py, items)?.into_any()
                }
            }
        }
        Value::Object(o) => {
            let d = PyDict::new(py);
            for (k, x) in o {
                d.set_item(k, to_py(py, x)?)?;
            }
            d.into_any()
        }
    })
}

fn matrix_to_py<'py>(py: Python<'py>, m: &DMatrix<f64>) -> Bound<'py, PyAny> {
    Array2::from_shape_fn((m.nrows(), m.ncols()), |(i, j)| m[(i, j)])
        .into_pyarray(py)
        .into_any()
}

fn matrix_from_py(m: &PyArrayLike2<'_, f64, AllowTypeChange>) -> DMatrix<f64> {
    let a = m.as_array();
    let (r, c) = a.dim();
    DMatrix::from_fn(r, c, |i, j| a[(i, j)])
}

// ---------------------------------------------------------------------------------------------
// Scenarios.

/// A validated scenario: a built-in name (`holonomic`, `consensus`, `auv-range`, `auv-range-3d`)
/// or a TOML file, checked as the command line checks it.
#[pyclass(module = "obsloop", frozen)]
#[derive(Clone)]
struct Scenario {
    inner: sc::Scenario,
    /// The TOML it was read from and the name or path that named it, so a pickled scenario
    /// (sent to another process) is rebuilt by the same validation.
    text: String,
    source: String,
}

impl Scenario {
    fn parse(text: String, source: &str) -> PyResult<Self> {
        sc::Scenario::from_toml(&text, source)
            .map(|inner| Self {
                inner,
                text,
                source: source.to_string(),
            })
            .map_err(scenario_error)
    }
}

// ---------------------------------------------------------------------------------------------
// Overrides: a Python mapping merged into the scenario's TOML, which is then read again by the
// one validation of scenario files (so every message names the field as for a file).

/// A Python value as TOML: numbers, strings, booleans, lists/tuples, dicts with string keys, and
/// anything with `tolist()` (numpy arrays and scalars). `path` names it in errors.
fn py_to_toml(o: &Bound<'_, PyAny>, path: &str) -> PyResult<toml::Value> {
    use toml::Value as T;
    if o.is_instance_of::<PyBool>() {
        return Ok(T::Boolean(o.extract()?));
    }
    if o.is_instance_of::<PyInt>() {
        return o
            .extract::<i64>()
            .map(T::Integer)
            .map_err(|_| value_error(format!("{path}: integer out of range")));
    }
    if o.is_instance_of::<PyFloat>() {
        return Ok(T::Float(o.extract()?));
    }
    if o.is_instance_of::<PyString>() {
        return Ok(T::String(o.extract()?));
    }
    if let Ok(d) = o.cast::<PyDict>() {
        return Ok(T::Table(table_from_py(d, path)?));
    }
    if o.is_instance_of::<PyList>() || o.is_instance_of::<PyTuple>() {
        let items = o
            .try_iter()?
            .enumerate()
            .map(|(i, x)| py_to_toml(&x?, &format!("{path}[{i}]")))
            .collect::<PyResult<Vec<_>>>()?;
        return Ok(T::Array(items));
    }
    if o.hasattr("tolist")? {
        return py_to_toml(&o.call_method0("tolist")?, path);
    }
    Err(value_error(format!(
        "{path}: {} is not a scenario value (numbers, strings, booleans, lists, dicts)",
        o.get_type().name()?
    )))
}

/// A dict of overrides as a TOML table (`path` prefixes the keys in errors).
fn table_from_py(d: &Bound<'_, PyDict>, path: &str) -> PyResult<toml::Table> {
    let mut t = toml::Table::new();
    for (k, v) in d.iter() {
        let key: String = k
            .extract()
            .map_err(|_| value_error(format!("{path}: keys must be strings")))?;
        let sub = if path.is_empty() {
            key.clone()
        } else {
            format!("{path}.{key}")
        };
        t.insert(key, py_to_toml(&v, &sub)?);
    }
    Ok(t)
}

/// Merges `over` into `base`: tables key by key, anything else replaced. A table whose `kind`
/// changes (another measurement model) is replaced whole, since each kind has its own keys.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o))
                if o.get("kind").is_none_or(|kind| b.get("kind") == Some(kind)) =>
            {
                merge(b, o)
            }
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

impl Scenario {
    /// This scenario (with its current gains) with `over` merged into its TOML, validated again.
    fn overridden(&self, over: toml::Table) -> PyResult<Self> {
        let mut t: toml::Table = self
            .text
            .parse()
            .map_err(|e| PyRuntimeError::new_err(format!("scenario text: {e}")))?;
        let g = &self.inner.gains;
        let gains: toml::Table = [("k1", &g.k1), ("k2", &g.k2), ("k3", &g.k3), ("k4", &g.k4)]
            .into_iter()
            .map(|(k, v)| {
                let row = v.iter().map(|x| toml::Value::Float(*x)).collect();
                (k.to_string(), toml::Value::Array(row))
            })
            .collect();
        t.insert("gains".into(), toml::Value::Table(gains));
        merge(&mut t, over);
        Self::parse(t.to_string(), &self.source)
    }

    /// [`Scenario::overridden`] with `[cost] x0_set` and `aggregate` when given.
    fn with_set(
        &self,
        x0_set: Option<&Bound<'_, PyAny>>,
        aggregate: Option<&str>,
    ) -> PyResult<Self> {
        if x0_set.is_none() && aggregate.is_none() {
            return Ok(self.clone());
        }
        let mut cost = toml::Table::new();
        if let Some(x) = x0_set {
            cost.insert("x0_set".into(), py_to_toml(x, "cost.x0_set")?);
        }
        if let Some(a) = aggregate {
            cost.insert("aggregate".into(), toml::Value::String(a.to_string()));
        }
        self.overridden(
            [("cost".to_string(), toml::Value::Table(cost))]
                .into_iter()
                .collect(),
        )
    }
}

/// What `__reduce__` returns: the rebuilding function and its arguments.
type Reduced<'py> = (Bound<'py, PyAny>, (String, String, Bound<'py, PyAny>));

/// Unpickles a [`Scenario`]: its TOML, then its gains (which `with_gains` may have changed).
#[pyfunction]
fn _scenario_from(text: String, source: &str, gains: &Bound<'_, PyAny>) -> PyResult<Scenario> {
    Scenario::parse(text, source)?.with_gains(gains)
}

fn scenario_error(e: sc::ScenarioError) -> PyErr {
    py_err(Error::from(e))
}

#[pymethods]
impl Scenario {
    /// Loads a built-in scenario by name or a TOML file by path.
    #[new]
    fn new(source: &Bound<'_, PyAny>) -> PyResult<Self> {
        let path = fspath(source)?;
        Self::parse(sc::source_text(&path).map_err(scenario_error)?, &path)
    }

    /// Parses a scenario from TOML text; `name` prefixes syntax errors (as a path would).
    #[staticmethod]
    #[pyo3(signature = (text, name = "<string>"))]
    fn from_toml(text: &str, name: &str) -> PyResult<Self> {
        Self::parse(text.to_string(), name)
    }

    #[getter]
    fn name(&self) -> &str {
        &self.inner.name
    }
    /// States.
    #[getter]
    fn n(&self) -> usize {
        self.inner.n()
    }
    /// Inputs.
    #[getter]
    fn p(&self) -> usize {
        self.inner.p()
    }
    /// Outputs.
    #[getter]
    fn m(&self) -> usize {
        self.inner.m()
    }
    #[getter(A)]
    fn a<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        matrix_to_py(py, &self.inner.system.a)
    }
    #[getter(B)]
    fn b<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        matrix_to_py(py, &self.inner.system.b)
    }
    #[getter(Q)]
    fn q<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        matrix_to_py(py, &self.inner.system.q)
    }
    #[getter(R)]
    fn r<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        matrix_to_py(py, &self.inner.system.r)
    }
    /// `[cost] x0`.
    #[getter]
    fn x0<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        Array1::from(self.inner.cost.x0.clone())
            .into_pyarray(py)
            .into_any()
    }
    /// `[gains]` as a 4 × p array (rows k1..k4).
    #[getter]
    fn gains<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        table_to_py(py, &self.inner.gains)
    }
    /// `[cost]`: x0, eps, tf, alpha, w and objective.
    #[getter]
    fn cost<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let c = &self.inner.cost;
        let d = PyDict::new(py);
        d.set_item("x0", Array1::from(c.x0.clone()).into_pyarray(py))?;
        d.set_item("eps", c.eps)?;
        d.set_item("tf", c.tf)?;
        d.set_item("alpha", c.alpha)?;
        d.set_item("w", c.w)?;
        d.set_item("objective", c.objective.as_str())?;
        d.set_item("x0_set", self.x0_set(py)?)?;
        d.set_item(
            "aggregate",
            c.x0_set.as_ref().map(|_| c.aggregate.to_string()),
        )?;
        Ok(d)
    }
    /// `[cost] x0_set` as an N × n array (sampled sets already drawn), or `None`.
    #[getter]
    fn x0_set<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        self.inner
            .cost
            .x0_set
            .as_ref()
            .map(|rows| rows_to_py(py, rows))
            .transpose()
    }
    /// This scenario with `overrides` merged into its TOML (a dict of tables, e.g.
    /// `{"cost": {"w": 10.0}, "measurement": {"beacons": [[1, 2]]}}`), validated as a file is.
    fn with_overrides(&self, overrides: &Bound<'_, PyDict>) -> PyResult<Self> {
        self.overridden(table_from_py(overrides, "")?)
    }
    /// This scenario with `[cost] x0_set` (an N × n array of states, or a dict
    /// `{"kind": "box", "lo", "hi", "count", "seed"}` / `{"kind": "ball", "center", "radius",
    /// "count", "seed"}`) and `aggregate` (`"mean"`, `"max"`, `"max:τ"`, `"cvar:β"`).
    #[pyo3(signature = (x0_set, aggregate = None))]
    fn with_x0_set(&self, x0_set: &Bound<'_, PyAny>, aggregate: Option<&str>) -> PyResult<Self> {
        self.with_set(Some(x0_set), aggregate)
    }
    /// `[runtime] rate_hz`, the rate whose sampled-data bound `evaluate` and `optimise` report.
    #[getter]
    fn rate_hz(&self) -> f64 {
        self.inner.runtime.rate_hz
    }
    /// This scenario with other gains (a 4 × p array or a dict of k1..k4), validated as a
    /// scenario file's `[gains]` table is.
    fn with_gains(&self, gains: &Bound<'_, PyAny>) -> PyResult<Self> {
        let mut inner = self.inner.clone();
        inner.gains = gains_table(gains)?;
        check_sizes(&inner)?;
        Ok(Self {
            inner,
            text: self.text.clone(),
            source: self.source.clone(),
        })
    }
    fn __reduce__<'py>(&self, py: Python<'py>) -> PyResult<Reduced<'py>> {
        let rebuild = py.import("obsloop._obsloop")?.getattr("_scenario_from")?;
        let gains = table_to_py(py, &self.inner.gains);
        Ok((rebuild, (self.text.clone(), self.source.clone(), gains)))
    }
    fn __repr__(&self) -> String {
        format!(
            "Scenario({:?}: n={}, p={}, m={})",
            self.inner.name,
            self.inner.n(),
            self.inner.p(),
            self.inner.m()
        )
    }
}

/// `os.fspath(source)`: a `str` or a path object.
fn fspath(source: &Bound<'_, PyAny>) -> PyResult<String> {
    let os = source.py().import("os")?;
    os.call_method1("fspath", (source,))?
        .extract::<String>()
        .map_err(|_| value_error("scenario: expected a built-in name or a path (str)"))
}

/// A `Scenario`, a built-in name or a path.
fn scenario_arg(source: &Bound<'_, PyAny>) -> PyResult<sc::Scenario> {
    match source.cast::<Scenario>() {
        Ok(s) => Ok(s.get().inner.clone()),
        Err(_) => Scenario::new(source).map(|s| s.inner),
    }
}

fn table_to_py<'py>(py: Python<'py>, t: &GainsTable) -> Bound<'py, PyAny> {
    let rows = [&t.k1, &t.k2, &t.k3, &t.k4];
    let p = t.k1.len();
    Array2::from_shape_fn((4, p), |(j, i)| rows[j].get(i).copied().unwrap_or(f64::NAN))
        .into_pyarray(py)
        .into_any()
}

/// Gains from Python: a 4 × p array-like (rows k1..k4, python-control's layout of a gain
/// matrix) or a mapping with exactly the keys k1..k4.
fn gains_table(g: &Bound<'_, PyAny>) -> PyResult<GainsTable> {
    if let Ok(d) = g.cast::<PyDict>() {
        let mut rows: [Option<Vec<f64>>; 4] = Default::default();
        for (k, v) in d.iter() {
            let key: String = k
                .extract()
                .map_err(|_| value_error("gains: keys must be k1, k2, k3, k4"))?;
            let j = GAIN_NAMES.iter().position(|n| *n == key).ok_or_else(|| {
                value_error(format!(
                    "gains: unknown key `{key}` (expected k1, k2, k3, k4)"
                ))
            })?;
            let arr: Vec<f64> = v
                .extract()
                .or_else(|_| {
                    let np = v.py().import("numpy")?;
                    np.call_method1("asarray", (v, "float64"))?
                        .call_method0("tolist")?
                        .extract()
                })
                .map_err(|_| {
                    value_error(format!(
                        "gains.{key}: expected a list of numbers, one per input"
                    ))
                })?;
            rows[j] = Some(arr);
        }
        let [k1, k2, k3, k4] = rows;
        let need = |r: Option<Vec<f64>>, name: &str| {
            r.ok_or_else(|| value_error(format!("gains.{name}: missing (give k1, k2, k3, k4)")))
        };
        return Ok(GainsTable {
            k1: need(k1, "k1")?,
            k2: need(k2, "k2")?,
            k3: need(k3, "k3")?,
            k4: need(k4, "k4")?,
        });
    }
    let arr: PyArrayLike2<'_, f64, AllowTypeChange> = g.extract().map_err(|_| {
        value_error("gains: expected a 4 x p array (rows k1..k4) or a dict of k1..k4 lists")
    })?;
    let a = arr.as_array();
    if a.nrows() != 4 {
        return Err(value_error(format!(
            "gains: expected 4 rows (k1..k4), got an array of shape ({}, {})",
            a.nrows(),
            a.ncols()
        )));
    }
    let row = |j: usize| a.row(j).to_vec();
    Ok(GainsTable {
        k1: row(0),
        k2: row(1),
        k3: row(2),
        k4: row(3),
    })
}

/// Checks the gains (and everything else sized) of `s` as loading a scenario does.
fn check_sizes(s: &sc::Scenario) -> PyResult<()> {
    struct Check;
    impl WithDims for Check {
        type Output = ();
        fn run<N: Dim, NU: InputDim, M: Dim>(self, _: &SizedScenario<N, NU, M>)
        where
            DefaultAllocator: Alloc<N, NU, M>,
        {
        }
    }
    s.with_dims(Check).map_err(scenario_error)
}

/// The scenario argument with an initial-state set and aggregate (when given).
fn scenario_set(
    source: &Bound<'_, PyAny>,
    x0_set: Option<&Bound<'_, PyAny>>,
    aggregate: Option<&str>,
) -> PyResult<sc::Scenario> {
    if x0_set.is_none() && aggregate.is_none() {
        return scenario_arg(source);
    }
    let s = match source.cast::<Scenario>() {
        Ok(s) => s.get().clone(),
        Err(_) => Scenario::new(source)?,
    };
    Ok(s.with_set(x0_set, aggregate)?.inner)
}

/// The scenario argument with `gains` (when given) in place of its `[gains]`.
fn scenario_with(
    source: &Bound<'_, PyAny>,
    gains: Option<&Bound<'_, PyAny>>,
) -> PyResult<sc::Scenario> {
    let mut s = scenario_arg(source)?;
    if let Some(g) = gains {
        s.gains = gains_table(g)?;
    }
    Ok(s)
}

fn objective_arg(o: Option<&str>) -> PyResult<Option<Objective>> {
    o.map(|o| {
        serde_json::from_value(Value::String(o.to_string())).map_err(|_| {
            let names: Vec<&str> = Objective::ALL.iter().map(|o| o.as_str()).collect();
            value_error(format!(
                "objective: unknown `{o}` (expected one of {})",
                names.join(", ")
            ))
        })
    })
    .transpose()
}

// ---------------------------------------------------------------------------------------------
// The functions.

/// Eq. `CARE`: `(K, P, E)` with `K = R⁻¹BᵀP`, `P` the stabilising solution and `E` the
/// eigenvalues of `A − BK`, as python-control's `lqr`.
#[pyfunction]
#[pyo3(name = "lqr", signature = (a, b, q, r))]
fn lqr_py<'py>(
    py: Python<'py>,
    a: PyArrayLike2<'py, f64, AllowTypeChange>,
    b: PyArrayLike2<'py, f64, AllowTypeChange>,
    q: PyArrayLike2<'py, f64, AllowTypeChange>,
    r: PyArrayLike2<'py, f64, AllowTypeChange>,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let (a, b, q, r) = (
        matrix_from_py(&a),
        matrix_from_py(&b),
        matrix_from_py(&q),
        matrix_from_py(&r),
    );
    let (sol, eig) = py
        .detach(|| {
            obsloop_core::lqr::solve_care(&a, &b, &q, &r).map(|sol| {
                let closed = &a - &b * &sol.k;
                let eig = closed.complex_eigenvalues();
                (sol, eig)
            })
        })
        .map_err(|e| value_error(e.to_string()))?;
    let e: Vec<Complex64> = eig.iter().map(|z| Complex64::new(z.re, z.im)).collect();
    Ok((
        matrix_to_py(py, &sol.k),
        matrix_to_py(py, &sol.p),
        Array1::from(e).into_pyarray(py).into_any(),
    ))
}

/// `obsloop evaluate --json` of `scenario` (with `gains` in place of its own, and an
/// initial-state set and aggregate, when given).
#[pyfunction]
#[pyo3(signature = (scenario, gains = None, *, objective = None, rate_hz = None, x0_set = None,
    aggregate = None))]
fn evaluate<'py>(
    py: Python<'py>,
    scenario: &Bound<'py, PyAny>,
    gains: Option<&Bound<'py, PyAny>>,
    objective: Option<&str>,
    rate_hz: Option<f64>,
    x0_set: Option<&Bound<'py, PyAny>>,
    aggregate: Option<&str>,
) -> PyResult<Bound<'py, PyAny>> {
    let mut s = scenario_set(scenario, x0_set, aggregate)?;
    if let Some(g) = gains {
        s.gains = gains_table(g)?;
    }
    let objective = objective_arg(objective)?;
    let v = py
        .detach(|| report::evaluate(&s, objective, report::rate_hz(rate_hz, &s)?))
        .map_err(py_err)?;
    to_py(py, &v)
}

struct Gram;

impl WithDims for Gram {
    type Output = Result<DMatrix<f64>, Error>;
    fn run<N: Dim, NU: InputDim, M: Dim>(self, s: &SizedScenario<N, NU, M>) -> Self::Output
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        // The evaluation behind `evaluate`'s `gramian.matrix`, so both give the same matrix.
        let ev = scenario_evaluator(s)
            .evaluate(&s.gains)
            .map_err(|e| Error::Failed(format!("integration failed: {e}")))?;
        let g = &ev.gramian.matrix;
        Ok(DMatrix::from_fn(g.nrows(), g.ncols(), |i, j| g[(i, j)]))
    }
}

/// The empirical observability Gramian (eq. `EmpObsGram`) of the closed loop of `scenario`
/// under `gains`, as python-control's `gram(sys, 'o')` names it.
#[pyfunction]
#[pyo3(signature = (scenario, r#type = "o", gains = None))]
fn gram<'py>(
    py: Python<'py>,
    scenario: &Bound<'py, PyAny>,
    r#type: &str,
    gains: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    if r#type != "o" {
        return Err(value_error(format!(
            "type: `{type}` is not available: obsloop computes the empirical observability \
             Gramian of a nonlinear measurement, type 'o'",
            type = r#type
        )));
    }
    let s = scenario_with(scenario, gains)?;
    let m = py
        .detach(|| s.with_dims(Gram).map_err(Error::from)?)
        .map_err(py_err)?;
    Ok(matrix_to_py(py, &m))
}

/// `obsloop optimise --json` of `scenario`.
#[pyfunction]
#[pyo3(signature = (scenario, *, method = "bfgs", restarts = None, max_iterations = None,
    seed = None, threads = None, objective = None, rate_hz = None, x0_set = None,
    aggregate = None, hessian = true))]
#[allow(clippy::too_many_arguments)]
fn optimise<'py>(
    py: Python<'py>,
    scenario: &Bound<'py, PyAny>,
    method: &str,
    restarts: Option<usize>,
    max_iterations: Option<usize>,
    seed: Option<u64>,
    threads: Option<usize>,
    objective: Option<&str>,
    rate_hz: Option<f64>,
    x0_set: Option<&Bound<'py, PyAny>>,
    aggregate: Option<&str>,
    hessian: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let s = scenario_set(scenario, x0_set, aggregate)?;
    let method: SolverKind = serde_json::from_value(Value::String(method.to_string()))
        .map_err(|_| value_error(format!("method: unknown `{method}` (expected bfgs or pg)")))?;
    let objective = objective_arg(objective)?;
    let v = py
        .detach(|| {
            let mut req = OptimiseRequest::at_rate(report::rate_hz(rate_hz, &s)?);
            req.method = method;
            req.restarts = restarts;
            req.max_iterations = max_iterations;
            req.threads = threads;
            req.objective = objective;
            req.hessian = hessian;
            if let Some(seed) = seed {
                req.seed = seed;
            }
            report::optimise(&s, &req, &mut |_| {}).map(|(v, _)| v)
        })
        .map_err(py_err)?;
    to_py(py, &v)
}

struct Simulate(SimOptions);

impl WithDims for Simulate {
    type Output = Result<SimRun, Error>;
    fn run<N: Dim, NU: InputDim, M: Dim>(self, s: &SizedScenario<N, NU, M>) -> Self::Output
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        // As `obsloop simulate`: the scenario's gains (already replaced when given).
        obsloop_core::sim::simulate(s, s.gains.clone(), &self.0)
            .map_err(|e| Error::Input(e.to_string()))
    }
}

fn rows_to_py<'py>(py: Python<'py>, rows: &[Vec<f64>]) -> PyResult<Bound<'py, PyAny>> {
    let c = rows.first().map_or(0, Vec::len);
    let flat: Vec<f64> = rows.iter().flatten().copied().collect();
    Ok(Array2::from_shape_vec((rows.len(), c), flat)
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?
        .into_pyarray(py)
        .into_any())
}

/// One closed-loop run (plant, noisy sensor, EKF, controller) as `obsloop simulate`: the time
/// series as arrays (row k is sample k) and `summary`, the `simulate --json` object.
#[pyfunction]
#[pyo3(signature = (scenario, gains = None, *, seed = 1, estimate = false, x0 = None, tf = None))]
fn simulate<'py>(
    py: Python<'py>,
    scenario: &Bound<'py, PyAny>,
    gains: Option<&Bound<'py, PyAny>>,
    seed: u64,
    estimate: bool,
    x0: Option<Vec<f64>>,
    tf: Option<f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let s = scenario_with(scenario, gains)?;
    let opts = SimOptions {
        seed,
        use_estimate: estimate,
        x0,
        tf,
        ..SimOptions::default()
    };
    let run = py
        .detach(|| s.with_dims(Simulate(opts)).map_err(Error::from)?)
        .map_err(py_err)?;
    let d = PyDict::new(py);
    d.set_item("t", Array1::from(run.t.clone()).into_pyarray(py))?;
    for (k, rows) in [
        ("x", &run.x),
        ("x_hat", &run.x_hat),
        ("sigma", &run.sigma),
        ("u", &run.u),
        ("y", &run.y),
    ] {
        d.set_item(k, rows_to_py(py, rows)?)?;
    }
    d.set_item(
        "y_valid",
        Array1::from(run.y_valid.clone()).into_pyarray(py),
    )?;
    d.set_item("nis", Array1::from(run.nis.clone()).into_pyarray(py))?;
    d.set_item(
        "skipped",
        Array1::from(run.skipped.clone()).into_pyarray(py),
    )?;
    d.set_item(
        "estimate_error",
        Array1::from(run.estimate_error()).into_pyarray(py),
    )?;
    let summary =
        serde_json::to_value(&run.summary).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    d.set_item("summary", to_py(py, &summary)?)?;
    Ok(d)
}

#[pymodule]
fn _obsloop(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Scenario>()?;
    m.add_function(wrap_pyfunction!(_scenario_from, m)?)?;
    m.add_function(wrap_pyfunction!(lqr_py, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(gram, m)?)?;
    m.add_function(wrap_pyfunction!(optimise, m)?)?;
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    let names: Vec<&str> = sc::BUILTIN.iter().map(|(n, _)| *n).collect();
    m.add("BUILTIN_SCENARIOS", names)?;
    Ok(())
}
