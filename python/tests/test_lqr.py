"""`lqr` against SciPy's CARE solver, and against the scenario path of the library."""

from types import SimpleNamespace

import numpy as np
import pytest
import scipy.linalg

import obsloop


def random_system(rng, n, p):
    a = rng.standard_normal((n, n))
    b = rng.standard_normal((n, p))
    g = rng.standard_normal((n, n))
    q = g @ g.T + n * np.eye(n)
    h = rng.standard_normal((p, p))
    r = h @ h.T + np.eye(p)
    return a, b, q, r


@pytest.mark.parametrize("n,p", [(1, 1), (2, 1), (4, 2), (6, 3), (12, 4)])
def test_lqr_matches_scipy_solve_continuous_are(n, p):
    rng = np.random.default_rng(1000 * n + p)
    a, b, q, r = random_system(rng, n, p)
    k, pm, e = obsloop.lqr(a, b, q, r)
    p_ref = scipy.linalg.solve_continuous_are(a, b, q, r)
    k_ref = np.linalg.solve(r, b.T @ p_ref)
    assert k.shape == (p, n) and pm.shape == (n, n) and e.shape == (n,)
    scale = np.linalg.norm(p_ref)
    assert np.linalg.norm(pm - p_ref) <= 1e-9 * scale
    assert np.linalg.norm(k - k_ref) <= 1e-9 * max(np.linalg.norm(k_ref), 1.0)
    # E: the closed-loop eigenvalues, as python-control returns them.
    e_ref = np.linalg.eigvals(a - b @ k_ref)
    assert np.allclose(np.sort_complex(e), np.sort_complex(e_ref), rtol=1e-8, atol=1e-10)
    assert np.all(e.real < 0)


def test_lqr_of_a_system_object_and_scalar_weights():
    # python-control's lqr(sys, Q, R) with a scalar R for one input.
    a = np.array([[0.0, 1.0], [0.0, 0.0]])
    b = np.array([[0.0], [1.0]])
    k, pm, _ = obsloop.lqr(SimpleNamespace(A=a, B=b), np.eye(2), 1.0)
    k2, pm2, _ = obsloop.lqr(a, b, np.eye(2), [[1.0]])
    assert k.tobytes() == k2.tobytes() and pm.tobytes() == pm2.tobytes()
    # The double integrator's known LQR gain for Q = I, R = 1: K = [1, sqrt(3)].
    assert np.allclose(k, [[1.0, np.sqrt(3.0)]], rtol=1e-12)


def test_lqr_equals_the_scenarios_k_lqr_bitwise():
    sc = obsloop.Scenario("holonomic")
    k, pm, _ = obsloop.lqr(sc.A, sc.B, sc.Q, sc.R)
    ev = obsloop.evaluate(sc)
    assert k.tobytes() == ev["k_lqr"].tobytes()
    assert pm.tobytes() == ev["p"].tobytes()


def test_lqr_refuses_an_unstabilisable_system_naming_it():
    a = np.diag([1.0, -1.0])
    b = np.array([[0.0], [1.0]])
    with pytest.raises(ValueError, match=r"\(system.a, system.b\) is not stabilisable"):
        obsloop.lqr(a, b, np.eye(2), np.eye(1))
