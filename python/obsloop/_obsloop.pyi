"""Type stubs of the compiled module (python/src/lib.rs)."""

from __future__ import annotations

import os
from typing import Any, Literal, Mapping, Optional, Sequence, TypedDict, Union, final, type_check_only

import numpy as np
import numpy.typing as npt
from typing_extensions import NotRequired

_FloatArray = npt.NDArray[np.float64]
_ArrayLike = npt.ArrayLike

__all__ = [
    "Scenario",
    "_scenario_from",
    "lqr",
    "evaluate",
    "gram",
    "optimise",
    "simulate",
    "BUILTIN_SCENARIOS",
]

BUILTIN_SCENARIOS: list[str]

_Objective = Literal["trace", "min_eig", "log_det", "inv_trace"]
# A 4 x p array (rows k1..k4) or a mapping with exactly the keys k1..k4.
_GainsLike = Union[_ArrayLike, Mapping[str, _ArrayLike]]
_ScenarioLike = Union["Scenario", str, os.PathLike[str]]
# `[cost] x0_set`: an N x n array of states, or {"kind": "box", "lo", "hi", "count", "seed"} /
# {"kind": "ball", "center", "radius", "count", "seed"}.
_X0SetLike = Union[_ArrayLike, Mapping[str, Any]]
# "mean", "max", "max:TEMPERATURE" or "cvar:LEVEL".
_Aggregate = str

@final
class Scenario:
    """A validated scenario: a built-in name or a TOML file, checked as the command line does."""

    def __new__(cls, source: Union[str, os.PathLike[str]]) -> Scenario: ...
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
    def A(self) -> _FloatArray: ...
    @property
    def B(self) -> _FloatArray: ...
    @property
    def Q(self) -> _FloatArray: ...
    @property
    def R(self) -> _FloatArray: ...
    @property
    def x0(self) -> _FloatArray: ...
    @property
    def gains(self) -> _FloatArray: ...
    @property
    def cost(self) -> dict[str, Any]: ...
    @property
    def rate_hz(self) -> float: ...
    @property
    def x0_set(self) -> Optional[_FloatArray]: ...
    def with_gains(self, gains: _GainsLike) -> Scenario: ...
    def with_overrides(self, overrides: Mapping[str, Any]) -> Scenario: ...
    def with_x0_set(self, x0_set: _X0SetLike, aggregate: Optional[_Aggregate] = None) -> Scenario: ...
    def __reduce__(self) -> tuple[Any, tuple[str, str, _FloatArray]]: ...

@type_check_only
class Measures(TypedDict):
    trace: float
    min_eig: float
    log_det: float
    inv_trace: Optional[float]
    cond: Optional[float]

@type_check_only
class ObjectiveMeasures(TypedDict):
    j_by_objective: dict[str, float]
    gramian: Measures
    discounted_gramian: Measures

@type_check_only
class GramianStats(TypedDict):
    trace: float
    min_eig: float
    max_eig: float
    det: float
    cond: Optional[float]
    matrix: _FloatArray

@type_check_only
class GainRows(TypedDict):
    k1: _FloatArray
    k2: _FloatArray
    k3: _FloatArray
    k4: _FloatArray

@type_check_only
class SampledBound(TypedDict):
    rate_hz: float
    k1_max: Union[_FloatArray, list[Optional[float]]]
    refused: Optional[str]

@type_check_only
class Integrator(TypedDict):
    method: str
    steps: int
    rejected: int
    rhs_evals: int

@type_check_only
class Spread(TypedDict):
    min: float
    mean: float
    max: float

@type_check_only
class PerStart(TypedDict):
    x0: _FloatArray
    j: _FloatArray
    min_eig: _FloatArray
    theorem1_margin: _FloatArray
    weight: _FloatArray

@type_check_only
class X0SetReport(TypedDict):
    """The aggregate J over the initial-state set and its spread (only with a set)."""

    aggregate: str
    count: int
    j: float
    gradient: GainRows
    j_spread: Spread
    min_eig_spread: Spread
    theorem1_margin_spread: Spread
    theorem1_violated: bool
    per_start: PerStart

@type_check_only
class EvaluateResult(TypedDict):
    """The object ``obsloop evaluate --json`` prints; lists of numbers are arrays."""

    scenario: str
    n: int
    p_inputs: int
    m: int
    p: _FloatArray
    k_lqr: _FloatArray
    care_residual: float
    x0: _FloatArray
    gains: GainRows
    u_x0: _FloatArray
    j: float
    objective: _Objective
    measures: ObjectiveMeasures
    gramian: GramianStats
    gradient: GainRows
    sampled_bound: SampledBound
    theorem1_margin: float
    theorem1_margin_t: float
    theorem1_violated: bool
    x_final: _FloatArray
    integrator: Integrator
    x0_set: NotRequired[X0SetReport]

@type_check_only
class GramianBrief(TypedDict):
    trace: float
    min_eig: float
    max_eig: float
    det: float

@type_check_only
class StartOutcome(TypedDict):
    start: int
    j: float
    iterations: int
    termination: str

@type_check_only
class OptimiseResult(TypedDict):
    """The object ``obsloop optimise --json`` prints; lists of numbers are arrays."""

    scenario: str
    method: str
    threads: int
    k: GainRows
    j: float
    j_lqr: float
    objective: _Objective
    measures_opt: ObjectiveMeasures
    measures_lqr: ObjectiveMeasures
    gramian_opt: GramianBrief
    gramian_lqr: GramianBrief
    gradient: _FloatArray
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
    x_final: _FloatArray
    starts: list[StartOutcome]
    elapsed_s: float
    sampled_bound: SampledBound
    k1_box: _FloatArray
    x0_set: NotRequired[X0SetReport]

@type_check_only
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
    state_final: _FloatArray
    j: float
    skipped_updates: int
    gap_predictions: int
    invalid_readings: int
    mean_nis: float

@type_check_only
class SimulateResult(TypedDict):
    """Row k of every series is sample k (t = k T)."""

    t: _FloatArray
    x: _FloatArray
    x_hat: _FloatArray
    sigma: _FloatArray
    u: _FloatArray
    y: _FloatArray
    y_valid: npt.NDArray[np.bool_]
    nis: _FloatArray
    skipped: npt.NDArray[np.bool_]
    estimate_error: _FloatArray
    summary: SimSummary

def _scenario_from(text: str, source: str, gains: _GainsLike) -> Scenario: ...
def lqr(
    a: _ArrayLike, b: _ArrayLike, q: _ArrayLike, r: _ArrayLike
) -> tuple[_FloatArray, _FloatArray, npt.NDArray[np.complex128]]: ...
def evaluate(
    scenario: _ScenarioLike,
    gains: Optional[_GainsLike] = None,
    *,
    objective: Optional[_Objective] = None,
    rate_hz: Optional[float] = None,
    x0_set: Optional[_X0SetLike] = None,
    aggregate: Optional[_Aggregate] = None,
) -> EvaluateResult: ...
def gram(
    scenario: _ScenarioLike, type: Literal["o"] = "o", gains: Optional[_GainsLike] = None
) -> _FloatArray: ...
def optimise(
    scenario: _ScenarioLike,
    *,
    method: Literal["bfgs", "pg"] = "bfgs",
    restarts: Optional[int] = None,
    max_iterations: Optional[int] = None,
    seed: Optional[int] = None,
    threads: Optional[int] = None,
    objective: Optional[_Objective] = None,
    rate_hz: Optional[float] = None,
    x0_set: Optional[_X0SetLike] = None,
    aggregate: Optional[_Aggregate] = None,
    hessian: bool = True,
) -> OptimiseResult: ...
def simulate(
    scenario: _ScenarioLike,
    gains: Optional[_GainsLike] = None,
    *,
    seed: int = 1,
    estimate: bool = False,
    x0: Optional[Sequence[float]] = None,
    tf: Optional[float] = None,
) -> SimulateResult: ...
