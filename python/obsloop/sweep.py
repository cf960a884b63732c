"""Parameter sweeps of obsloop on Dask distributed: a grid or a random sample of scenario
overrides (initial-state sets, ``w``, ``alpha``, objectives, sensor layouts, any ``[table] key``),
one ``optimise`` or ``evaluate`` per point on the cluster's workers, returned as a pandas
DataFrame of the gains, ``J``, ``λ_min(W)`` and the Theorem 1 margin.

The cluster is Dask's own: ``sweep(..., address=None)`` starts a ``LocalCluster`` of worker
processes on this machine; ``address="tcp://HOST:8786"`` connects to a scheduler started with
``dask scheduler`` whose workers (``dask worker tcp://HOST:8786``) run anywhere the obsloop wheel
is installed. Nothing else changes between the two. obsloop has no scheduler, queue or protocol
of its own: a point is a plain Python call, its scenario travels pickled (its TOML text).

From the command line::

    python -m obsloop.sweep --scenario holonomic --grid w=10,50 --grid alpha=1,3 --out sweep.csv
    python -m obsloop.sweep --scheduler tcp://HOST:8786 --scenario holonomic --grid w=10,50

Dask and pandas are needed only here (``pip install "dask[distributed]" pandas``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import random
from typing import Any, Iterable, Mapping, Optional, Sequence

import numpy as np

from . import _obsloop

Scenario = _obsloop.Scenario

#: The sweep axes with a short name, and the scenario key each sets (any other axis is a dotted
#: ``table.key`` path, e.g. ``"ekf.process_noise"``, or ``"measurement"``: a whole table).
AXES = {
    "w": "cost.w",
    "alpha": "cost.alpha",
    "objective": "cost.objective",
    "x0_set": "cost.x0_set",
    "aggregate": "cost.aggregate",
    "tf": "cost.tf",
}

Point = dict[str, Any]


def grid(**axes: Sequence[Any]) -> list[Point]:
    """Every combination of the axes' values, in order (the last axis fastest)."""
    names = list(axes)
    return [dict(zip(names, values)) for values in itertools.product(*(axes[n] for n in names))]


def random_points(count: int, seed: int = 0, **axes: Any) -> list[Point]:
    """``count`` points, each axis drawn independently: a ``(lo, hi)`` tuple of numbers uniformly
    in ``[lo, hi)``, a list by a uniform choice of its entries. Seeded: the same call gives the
    same points."""
    rng = random.Random(seed)

    def draw(v: Any) -> Any:
        if isinstance(v, tuple) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v):
            return rng.uniform(float(v[0]), float(v[1]))
        if isinstance(v, list):
            return v[rng.randrange(len(v))]
        raise ValueError(f"random_points: an axis is a (lo, hi) tuple or a list, got {v!r}")

    return [{name: draw(v) for name, v in axes.items()} for _ in range(count)]


def overrides(point: Mapping[str, Any]) -> dict[str, Any]:
    """The scenario overrides (``Scenario.with_overrides``) of one point. An axis whose value is
    ``None`` leaves the scenario's own setting."""
    out: dict[str, Any] = {}
    for name, value in point.items():
        if value is None:
            continue
        path = AXES.get(name, name).split(".")
        table = out
        for key in path[:-1]:
            table = table.setdefault(key, {})
        table[path[-1]] = value
    return out


def _flat_gains(k: Mapping[str, Any]) -> dict[str, float]:
    return {f"{g}[{i}]": float(v) for g in ("k1", "k2", "k3", "k4") for i, v in enumerate(k[g])}


def _label(value: Any) -> Any:
    """A point's value as a table cell: numbers and strings as they are, anything else (a set, a
    layout) as compact JSON."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.ndarray):
        value = value.tolist()
    return json.dumps(value, separators=(",", ":"))


def run_point(
    scenario: Any,
    point: Mapping[str, Any],
    mode: str = "optimise",
    gains: Any = None,
    options: Optional[Mapping[str, Any]] = None,
) -> dict[str, Any]:
    """One point: ``optimise`` (or ``evaluate`` of ``gains``, default the scenario's) of the
    scenario with the point's overrides; the table row. What a worker runs; also callable
    directly (the result is the same)."""
    sc = scenario if isinstance(scenario, Scenario) else Scenario(scenario)
    sc = sc.with_overrides(overrides(point))
    row: dict[str, Any] = {name: _label(v) for name, v in point.items()}
    options = dict(options or {})
    if mode == "optimise":
        r = _obsloop.optimise(sc, **options)
        row.update(_flat_gains(r["k"]))
        row.update(
            j=r["j"],
            j_lqr=r["j_lqr"],
            min_eig=r["gramian_opt"]["min_eig"],
            theorem1_margin=r["theorem1_margin"],
            theorem1_ok=r["theorem1_ok"],
            w_final=r["w"],
        )
    elif mode == "evaluate":
        r = _obsloop.evaluate(sc, gains, **options)
        row.update(_flat_gains(r["gains"]))
        row.update(
            j=r["j"],
            min_eig=r["gramian"]["min_eig"],
            theorem1_margin=r["theorem1_margin"],
            theorem1_ok=not r["theorem1_violated"],
        )
    else:
        raise ValueError(f"mode: `{mode}` (expected optimise or evaluate)")
    s = r.get("x0_set")
    if s is not None:
        # With a set, J is the aggregate and the index and margin are the worst start's.
        row.update(
            j=s["j"],
            min_eig=s["min_eig_spread"]["min"],
            theorem1_margin=s["theorem1_margin_spread"]["min"],
            theorem1_ok=not s["theorem1_violated"],
            j_start_min=s["j_spread"]["min"],
            j_start_max=s["j_spread"]["max"],
            starts=s["count"],
        )
    return row


def sweep(
    scenario: Any,
    points: Iterable[Mapping[str, Any]],
    *,
    mode: str = "optimise",
    gains: Any = None,
    options: Optional[Mapping[str, Any]] = None,
    client: Any = None,
    address: Optional[str] = None,
    workers: Optional[int] = None,
) -> Any:
    """Runs every point on a Dask cluster; a DataFrame, one row per point in the given order.

    ``client``: a ``dask.distributed.Client`` to use. Else ``address`` (``"tcp://HOST:8786"``) of a
    running scheduler. Else a ``LocalCluster`` of ``workers`` processes (default: one per core),
    one thread each, closed afterwards. ``options`` go to ``optimise``/``evaluate`` on the worker
    (default ``threads=1``: a worker is one core, and the cluster spreads the points)."""
    import pandas as pd
    from dask.distributed import Client, LocalCluster

    points = [dict(p) for p in points]
    opts = {"threads": 1, **(options or {})} if mode == "optimise" else dict(options or {})
    cluster = None
    own = client is None
    if client is None:
        if address is None:
            cluster = LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
            )
            client = Client(cluster)
        else:
            client = Client(address)
    try:
        sc = scenario if isinstance(scenario, Scenario) else Scenario(scenario)
        futures = client.map(
            run_point,
            [sc] * len(points),
            points,
            mode=mode,
            gains=gains,
            options=opts,
            pure=False,
        )
        rows = client.gather(futures)
    finally:
        if own:
            client.close()
        if cluster is not None:
            cluster.close()
    return pd.DataFrame(rows)


def _axis(text: str) -> tuple[str, list[Any]]:
    """``name=v1,v2,...`` (each value JSON if it parses, else a string)."""
    name, _, values = text.partition("=")
    if not name or not values:
        raise argparse.ArgumentTypeError(f"--grid {text}: expected NAME=V1,V2,...")

    def parse(v: str) -> Any:
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v

    if values.startswith("["):
        return name, parse(values)
    return name, [parse(v) for v in values.split(",")]


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m obsloop.sweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="holonomic", help="built-in name or TOML path")
    ap.add_argument("--grid", type=_axis, action="append", default=[], metavar="NAME=V1,V2",
                    help="an axis of the grid (repeat); values JSON, e.g. x0_set=[[[4,4],[3,-2]]]")
    ap.add_argument("--mode", choices=["optimise", "evaluate"], default="optimise")
    ap.add_argument("--scheduler", help="address of a running Dask scheduler (tcp://HOST:8786)")
    ap.add_argument("--workers", type=int, help="local worker processes (without --scheduler)")
    ap.add_argument("--out", help="write the table as CSV here (else print it)")
    args = ap.parse_args(argv)
    points = grid(**dict(args.grid)) if args.grid else [{}]
    table = sweep(args.scenario, points, mode=args.mode, address=args.scheduler,
                  workers=args.workers)
    if args.out:
        table.to_csv(args.out, index=False)
    else:
        print(table.to_string())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
