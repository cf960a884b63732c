"""Shared helpers: the `obsloop` command the results are compared with, and a bitwise comparison."""

from __future__ import annotations

import json
import os
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def cli() -> str:
    """The `obsloop` binary: $OBSLOOP_BIN (tests/python.rs passes the one cargo built), else the
    release build in target/. Without it the comparisons cannot run: a failure under CI."""
    path = os.environ.get("OBSLOOP_BIN") or str(ROOT / "target" / "release" / "obsloop")
    if not os.access(path, os.X_OK):
        msg = f"obsloop binary not found at {path} (cargo build --release, or set OBSLOOP_BIN)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return path


def run_cli(cli: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([cli, *args], capture_output=True, text=True, timeout=600)


def cli_json(cli: str, *args: str):
    r = run_cli(cli, *args, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def assert_bitwise(py, js, path: str = "$") -> None:
    """`py` (the package's result) equals `js` (the command's JSON, parsed) bit for bit: arrays
    element by element in their bits, floats in their bits, everything else by equality and type."""
    if isinstance(py, np.ndarray):
        ref = np.asarray(js, dtype=np.float64)
        assert py.dtype == np.float64, f"{path}: dtype {py.dtype}"
        assert py.shape == ref.shape, f"{path}: shape {py.shape} != {ref.shape}"
        assert py.tobytes() == ref.tobytes(), f"{path}: {py!r} != {ref!r}"
    elif isinstance(py, dict):
        assert isinstance(js, dict), f"{path}: dict against {type(js)}"
        assert sorted(py) == sorted(js), f"{path}: keys {sorted(py)} != {sorted(js)}"
        for k in py:
            assert_bitwise(py[k], js[k], f"{path}.{k}")
    elif isinstance(py, list):
        assert isinstance(js, list) and len(py) == len(js), f"{path}: {py!r} != {js!r}"
        for i, (a, b) in enumerate(zip(py, js)):
            assert_bitwise(a, b, f"{path}[{i}]")
    elif isinstance(py, float):
        assert isinstance(js, float), f"{path}: float {py!r} against {js!r}"
        assert _bits(py) == _bits(js), f"{path}: {py!r} != {js!r}"
    else:
        assert type(py) is type(js) and py == js, f"{path}: {py!r} != {js!r}"
