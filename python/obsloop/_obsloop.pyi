"""Type stubs of the compiled module (python/src/lib.rs)."""

from __future__ import annotations

import os
from typing import Any, Literal, Mapping, Optional, Sequence, TypedDict, Union

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
ArrayLike = npt.ArrayLike

BUILTIN_SCENARIOS: list[str]

Objective = Literal["trace", "min_eig", "log_det", "inv_trace"]
# A 4 x p array (rows k1..k4) or a mapping with exactly the keys k1..k4.
GainsLike = Union[ArrayLike, Mapping[str, ArrayLike]]
ScenarioLike = Union["Scenario", str, os.PathLike[str]]

class Scenario:
    """A validated scenario: a built-in name or a TOML file, checked as the command line does."""

    def __init__(self, source: Union[str, os.PathLike[str]]) -> None: ...
    @staticmethod
    def from_toml(text: str, name: str = "<string>") -> Scenario: ...
    @property
    def name(self) -> str: ...
    @property
    def n(self) -> int: ...
    @property
    def p(self) -> int: ...
    @property
    def m(self) -> int: ...
    @property
    def A(self) -> FloatArray: ...
    @property
    def B(self) -> FloatArray: ...
    @property
    def Q(self) -> FloatArray: ...
    @property
    def R(self) -> FloatArray: ...
    @property
    def x0(self) -> FloatArray: ...
    @property
    def gains(self) -> FloatArray: ...
    @property
    def cost(self) -> dict[str, Any]: ...
    @property
    def rate_hz(self) -> float: ...
    def with_gains(self, gains: GainsLike) -> Scenario: ...
    def __reduce__(self) -> tuple[Any, tuple[str, str, FloatArray]]: ...

class Measures(TypedDict):
    trace: float
    min_eig: float
    log_det: float
    inv_trace: Optional[float]
    cond: Optional[float]

class ObjectiveMeasures(TypedDict):
    j_by_objective: dict[str, float]
    gramian: Measures
    discounted_gramian: Measures

class GramianStats(TypedDict):
    trace: float
    min_eig: float
    max_eig: float
    det: float
    cond: Optional[float]
    matrix: FloatArray

class GainRows(TypedDict):
    k1: FloatArray
    k2: FloatArray
    k3: FloatArray
    k4: FloatArray

class SampledBound(TypedDict):
    rate_hz: float
    k1_max: Union[FloatArray, list[Optional[float]]]
    refused: Optional[str]

class Integrator(TypedDict):
    method: str
    steps: int
    rejected: int
    rhs_evals: int

class EvaluateResult(TypedDict):
    """The object ``obsloop evaluate --json`` prints; lists of numbers are arrays."""

    scenario: str
    n: int
    p_inputs: int
    m: int
    p: FloatArray
    k_lqr: FloatArray
    care_residual: float
    x0: FloatArray
    gains: GainRows
    u_x0: FloatArray
    j: float
    objective: Objective
    measures: ObjectiveMeasures
    gramian: GramianStats
    gradient: GainRows
    sampled_bound: SampledBound
    theorem1_margin: float
    theorem1_margin_t: float
    theorem1_violated: bool
    x_final: FloatArray
    integrator: Integrator

class GramianBrief(TypedDict):
    trace: float
    min_eig: float
    max_eig: float
    det: float

class StartOutcome(TypedDict):
    start: int
    j: float
    iterations: int
    termination: str

class OptimiseResult(TypedDict):
    """The object ``obsloop optimise --json`` prints; lists of numbers are arrays."""

    scenario: str
    method: str
    threads: int
    k: GainRows
    j: float
    j_lqr: float
    objective: Objective
    measures_opt: ObjectiveMeasures
    measures_lqr: ObjectiveMeasures
    gramian_opt: GramianBrief
    gramian_lqr: GramianBrief
    gradient: FloatArray
    projected_gradient: float
    termination: str
    iterations: int
    evaluations: int
    hessian_min_eig: Optional[float]
    hessian_max_eig: Optional[float]
    hessian_curvature: str
    hessian_free: list[str]
    hessian_inert: list[str]
    w: float
    alpha: float
    w_initial: float
    weight_halvings: int
    theorem1_ok: bool
    theorem1_margin: float
    x_final: FloatArray
    starts: list[StartOutcome]
    elapsed_s: float
    sampled_bound: SampledBound
    k1_box: FloatArray

class SimSummary(TypedDict):
    """The object ``obsloop simulate --json`` prints."""

    scenario: str
    seed: int
    use_estimate: bool
    sample_period: float
    samples: int
    estimate_error_initial: float
    estimate_error_final: float
    estimate_error_rms_last20: float
    inside_3sigma_fraction: float
    state_final: FloatArray
    j: float
    skipped_updates: int
    gap_predictions: int
    invalid_readings: int
    mean_nis: float

class SimulateResult(TypedDict):
    """Row k of every series is sample k (t = k T)."""

    t: FloatArray
    x: FloatArray
    x_hat: FloatArray
    sigma: FloatArray
    u: FloatArray
    y: FloatArray
    y_valid: npt.NDArray[np.bool_]
    nis: FloatArray
    skipped: npt.NDArray[np.bool_]
    estimate_error: FloatArray
    summary: SimSummary

def lqr(
    a: ArrayLike, b: ArrayLike, q: ArrayLike, r: ArrayLike
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.complex128]]: ...
def evaluate(
    scenario: ScenarioLike,
    gains: Optional[GainsLike] = None,
    *,
    objective: Optional[Objective] = None,
    rate_hz: Optional[float] = None,
) -> EvaluateResult: ...
def gram(
    scenario: ScenarioLike, type: Literal["o"] = "o", gains: Optional[GainsLike] = None
) -> FloatArray: ...
def optimise(
    scenario: ScenarioLike,
    *,
    method: Literal["bfgs", "pg"] = "bfgs",
    restarts: Optional[int] = None,
    max_iterations: Optional[int] = None,
    seed: Optional[int] = None,
    threads: Optional[int] = None,
    objective: Optional[Objective] = None,
    rate_hz: Optional[float] = None,
) -> OptimiseResult: ...
def simulate(
    scenario: ScenarioLike,
    gains: Optional[GainsLike] = None,
    *,
    seed: int = 1,
    estimate: bool = False,
    x0: Optional[Sequence[float]] = None,
    tf: Optional[float] = None,
) -> SimulateResult: ...
