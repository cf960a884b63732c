"""obsloop from Python: LQR, the empirical observability Gramian, and the evaluation, optimisation
and simulation of the paper's augmented feedback u = -(R^-1 + S(x)) B^T P x.

The numbers are those of the ``obsloop`` command line, computed by the same Rust code with the GIL
released: ``evaluate`` returns the object ``obsloop evaluate --json`` prints, ``optimise`` that of
``obsloop optimise --json``, ``simulate`` the time series of ``obsloop simulate --csv`` as arrays.
Bad input raises ``ValueError`` with the command's message, which names the field at fault.
"""

from __future__ import annotations

from typing import Any

import numpy as _np
import numpy.typing as _npt

from . import _obsloop
from ._obsloop import (
    BUILTIN_SCENARIOS,
    Scenario,
    evaluate,
    gram,
    optimise,
    simulate,
)

__all__ = [
    "BUILTIN_SCENARIOS",
    "Scenario",
    "evaluate",
    "gram",
    "lqr",
    "optimise",
    "simulate",
]


def lqr(
    *args: Any,
) -> tuple[_npt.NDArray[_np.float64], _npt.NDArray[_np.float64], _npt.NDArray[_np.complex128]]:
    """Linear-quadratic regulator, as python-control's ``lqr``: ``K, P, E = lqr(A, B, Q, R)``.

    ``K = R^-1 B^T P`` (the feedback is ``u = -K x``), ``P`` the stabilising solution of the
    continuous algebraic Riccati equation and ``E`` the closed-loop eigenvalues of ``A - B K``.
    Also ``lqr(sys, Q, R)`` for any ``sys`` with ``A`` and ``B`` attributes (a python-control
    ``StateSpace``). Scalars and 1-D arrays are taken as 1 x 1 and row matrices.
    """
    if len(args) == 3:
        sys, q, r = args
        try:
            a, b = sys.A, sys.B
        except AttributeError:
            raise ValueError("sys: lqr(sys, Q, R) needs a system with A and B attributes") from None
    elif len(args) == 4:
        a, b, q, r = args
    else:
        raise TypeError(f"lqr() takes (A, B, Q, R) or (sys, Q, R), got {len(args)} arguments")
    # python-control accepts a scalar R for one input; the solver takes 2-D float arrays.
    mats = [_np.atleast_2d(_np.asarray(m, dtype=_np.float64)) for m in (a, b, q, r)]
    return _obsloop.lqr(*mats)
