"""The shipped stubs match the compiled module (mypy's stubtest) and are installed with py.typed."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

import obsloop


def test_stubs_and_py_typed_are_installed():
    here = Path(obsloop.__file__).parent
    assert (here / "py.typed").is_file()
    assert (here / "_obsloop.pyi").is_file()


def test_stubs_match_the_compiled_module(tmp_path):
    try:
        import mypy  # noqa: F401
    except ImportError:
        if os.environ.get("CI"):
            pytest.fail("mypy is missing (pip install mypy)")
        pytest.skip("mypy is missing")
    r = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "--mypy-config-file", os.devnull, "obsloop._obsloop"],
        env={**os.environ, "MYPY_CACHE_DIR": str(tmp_path / "mypy")},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout + r.stderr
