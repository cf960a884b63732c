"""SciPy reference of the holonomic example against the obsloop package, back to back.

J (eq. ModCost, trace objective) by ``solve_ivp`` DOP853 at rtol 1e-10 of the augmented state
(x, the 2n perturbed trajectories, the running cost), and its gradient by forward sensitivities
(``dS/dt = F_y S + F_k``, Jacobians written out for this system: A = 0, B = Q = R = I, so P = K = I
and u = -(1 + S(x)) x; y = x2/x1). One optimisation: SciPy's L-BFGS-B with that gradient over the
scenario's box from its start, against ``obsloop.optimise(restarts=0, threads=1)``.

    python python/bench/scipy_holonomic.py [--repeat 5]

Prints one JSON object: the times (median of ``repeat``), J and the gradient from both, and their
differences.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import minimize

import obsloop

SC = obsloop.Scenario("holonomic")
C = SC.cost
EPS, TF, ALPHA, W = C["eps"], C["tf"], C["alpha"], C["w"]
X0 = np.asarray(C["x0"])
N, P = 2, 2
NY = N + 2 * N * N + 1  # x, x^{+i}, x^{-i}, J
NK = 4 * P  # gains k_{j,i}, index j*P + i (obsloop's layout)


def s_and_grads(k, z):
    """S_i(z), dS_i/dr and dS_i/dk_{j,i} (j = 0..3) for one trajectory z."""
    r = np.linalg.norm(z)
    k1, k2, k3, k4 = k
    e = np.exp(-k2 / r)
    sn, cs = np.sin(k3 * r + k4), np.cos(k3 * r + k4)
    s = k1 * e * sn**2
    ds_dr = k1 * e * (k2 / r**2) * sn**2 + k1 * e * 2 * sn * cs * k3
    ds_dk = np.stack([e * sn**2, -s / r, k1 * e * 2 * sn * cs * r, k1 * e * 2 * sn * cs])
    return r, s, ds_dr, ds_dk


def field(k, z):
    """u(z) = dz/dt, its Jacobian in z (N x N) and in k (N x NK)."""
    r, s, ds_dr, ds_dk = s_and_grads(k, z)
    u = -z * (1 + s)
    jz = -np.diag(1 + s) - np.outer(z * ds_dr, z / r)
    jk = np.zeros((N, NK))
    for j in range(4):
        for i in range(P):
            jk[i, j * P + i] = -z[i] * ds_dk[j, i]
    return u, jz, jk


def rhs(t, y, k, sens):
    zs = y[: NY - 1].reshape(2 * N + 1, N)
    dy = np.zeros(NY)
    fy = np.zeros((NY, NY))
    fk = np.zeros((NY, NK))
    u_x = None
    for v in range(2 * N + 1):
        u, jz, jk = field(k, zs[v])
        dy[v * N : (v + 1) * N] = u
        fy[v * N : (v + 1) * N, v * N : (v + 1) * N] = jz
        fk[v * N : (v + 1) * N] = jk
        if v == 0:
            u_x, jz_x, jk_x = u, jz, jk
    x = zs[0]
    c = W * np.exp(-ALPHA * t) / (4 * EPS**2)
    l2 = 0.0
    for i in range(N):
        zp, zm = zs[1 + 2 * i], zs[2 + 2 * i]
        d = zp[1] / zp[0] - zm[1] / zm[0]
        l2 += d * d
        grad = lambda z: np.array([-z[1] / z[0] ** 2, 1 / z[0]])  # noqa: E731
        fy[NY - 1, (1 + 2 * i) * N : (2 + 2 * i) * N] = -c * 2 * d * grad(zp)
        fy[NY - 1, (2 + 2 * i) * N : (3 + 2 * i) * N] = c * 2 * d * grad(zm)
    dy[NY - 1] = x @ x + u_x @ u_x - c * l2
    fy[NY - 1, :N] = 2 * x + 2 * jz_x.T @ u_x
    fk[NY - 1] = 2 * u_x @ jk_x
    if not sens:
        return dy
    s = y[NY:].reshape(NY, NK)
    return np.concatenate([dy, (fy @ s + fk).ravel()])


def y0(sens):
    zs = [X0]
    for i in range(N):
        e = np.zeros(N)
        e[i] = EPS
        zs += [X0 + e, X0 - e]
    y = np.concatenate([np.concatenate(zs), [0.0]])
    return np.concatenate([y, np.zeros(NY * NK)]) if sens else y


def scipy_j(kflat, sens=True):
    k = np.asarray(kflat).reshape(4, P)
    sol = solve_ivp(rhs, (0, TF), y0(sens), method="DOP853", rtol=1e-10, atol=1e-12, args=(k, sens))
    yf = sol.y[:, -1]
    j = yf[NY - 1]
    return (j, yf[NY:].reshape(NY, NK)[NY - 1]) if sens else j


def timed(f, repeat):
    out, times = None, []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    start = np.array([[0.5, 0.1], [1.0, 1.0], [1.0, 1.0], [0.5, 0.5]])
    sc = SC.with_gains(start)
    (j_sp, g_sp), t_sp = timed(lambda: scipy_j(start.ravel()), args.repeat)
    ev, t_ob = timed(lambda: obsloop.evaluate(sc), args.repeat * 20)
    g_ob = np.array([ev["gradient"][f"k{j + 1}"] for j in range(4)]).ravel()
    bounds_box = [(0.0, 3.0), (0.5, 20.0), (-5.0, 5.0), (0.0, np.pi / 2)]
    bounds = [bounds_box[j] for j in range(4) for _ in range(P)]
    opt_sp, t_opt_sp = timed(
        lambda: minimize(lambda k: scipy_j(k), start.ravel(), jac=True, method="L-BFGS-B", bounds=bounds),
        max(1, args.repeat // 5),
    )
    opt_ob, t_opt_ob = timed(lambda: obsloop.optimise(SC, restarts=0, threads=1), args.repeat)
    print(json.dumps({
        "evaluate_s": {"scipy_j_and_gradient": t_sp, "obsloop_evaluate": t_ob},
        "j": {"scipy": j_sp, "obsloop": ev["j"], "rel_diff": abs(j_sp - ev["j"]) / abs(ev["j"])},
        "gradient_max_rel_diff": float(np.max(np.abs(g_sp - g_ob)) / np.max(np.abs(g_ob))),
        "optimise_s": {"scipy_lbfgsb": t_opt_sp, "obsloop_optimise": t_opt_ob},
        "optimum_j": {"scipy": float(opt_sp.fun), "obsloop": opt_ob["j"]},
        "scipy_iterations": int(opt_sp.nit), "scipy_evaluations": int(opt_sp.nfev),
        "obsloop_iterations": opt_ob["iterations"], "obsloop_evaluations": opt_ob["evaluations"],
    }, indent=1))


if __name__ == "__main__":
    main()
