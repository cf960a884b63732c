"""What the example plant and sensor share: loading the generated contract module, reading the
run's `run.json`, the clock, and the `event` strategy's wake counter.

Standard library only (plus the `iceoryx2==0.10.0` wheel, imported by the callers).
"""

import ctypes
import importlib.util
import json
import mmap
import os
import sys
import time


def load_contract(path):
    """Imports the module `obsloop schema --python` wrote to `path`."""
    spec = importlib.util.spec_from_file_location("obsloop_contract", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def read_run(run_dir, timeout_s=30.0):
    """`run.json`, written by `obsloop run --external ...` when it starts (waited for)."""
    path = os.path.join(run_dir, "run.json")
    deadline = time.monotonic() + timeout_s
    while not os.path.exists(path):
        if time.monotonic() > deadline:
            sys.exit(f"{path} did not appear within {timeout_s} s: is `obsloop run --external` running?")
        time.sleep(0.01)
    time.sleep(0.01)
    with open(path) as f:
        return json.load(f)


def now_ns():
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def sleep_until_ns(t_ns, spin_ns=300_000):
    """Sleeps to `spin_ns` before `t_ns`, then spins: Python's sleep alone overshoots."""
    while True:
        left = t_ns - now_ns()
        if left <= 0:
            return
        if left > spin_ns:
            time.sleep((left - spin_ns) * 1e-9)


class Wake:
    """A topic's futex wake counter (`wake_file` in the contract): bump it after each sample so
    a subscriber waiting under `--wait event` wakes. Unused under hybrid and spin."""

    SYS_FUTEX = 202  # x86_64
    FUTEX_WAKE = 1

    def __init__(self, path):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
        os.ftruncate(fd, 4)
        self.map = mmap.mmap(fd, 4)
        os.close(fd)
        self.word = ctypes.c_uint32.from_buffer(self.map)
        self.syscall = ctypes.CDLL(None, use_errno=True).syscall
        self.syscall.restype = ctypes.c_long
        self.syscall.argtypes = [ctypes.c_long, ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_void_p]
        self.addr = ctypes.addressof(self.word)

    def notify(self):
        # One writer per topic, so a plain increment is the atomic add.
        self.word.value = (self.word.value + 1) & 0xFFFFFFFF
        self.syscall(self.SYS_FUTEX, self.addr, self.FUTEX_WAKE, 2**31 - 1, None)


def wake_for(contract, run, topic):
    if run["wait"] != "event":
        return None
    return Wake(contract.TOPICS[topic]["wake_file"])
