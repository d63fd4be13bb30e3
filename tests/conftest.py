"""Test helpers: start real daemons on a private bus.

`make test` runs pytest inside a private network namespace (see Makefile), so
udpm multicast never leaves this test run; every daemon gets its own port.
"""
import itertools
import os
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# The one place that touches sys.path: `make all` writes a .pth into the venv with these same three
# directories (Makefile: build/.pyready), so tools, bench scripts and tests import `simbus`, `resteer`,
# `policy`, `bench.X` without inserts; these lines only let `pytest` run without that .pth.
for _d in (ROOT, ROOT / "tools", ROOT / "build" / "lcmgen" / "python"):
    if str(_d) not in sys.path:
        sys.path.insert(0, str(_d))
import blas_pin  # noqa: E402,F401  (before numpy: the experts' OpenBLAS kernels of every CPU)
import procs  # noqa: E402
import waypoints  # noqa: E402
SIM = procs.SIM
_ports = itertools.count(7700 + (os.getpid() % 500) * 8)

TASKS = list(waypoints.TASKS.values())  # the scene's instructions, by task index


def bus_url() -> str:
    return f"udpm://239.255.76.67:{next(_ports)}?ttl=0"


class Daemon:
    def __init__(self, proc, stderr_path, sim_id):
        self.proc, self.stderr_path, self.sim_id = proc, stderr_path, sim_id

    def stderr_lines(self):
        return Path(self.stderr_path).read_text().splitlines()


@contextmanager
def sim_daemon(url, *args, sim_id="test-sim"):
    """Run build/resteer-sim on `url`; yields a Daemon, kills it afterwards."""
    assert SIM.exists(), "build the daemon first: make"
    err = tempfile.NamedTemporaryFile("w", suffix=".stderr", delete=False)
    proc = procs.start_sim(url, sim_id=sim_id, extra=args, stdout=subprocess.DEVNULL, stderr=err)
    try:
        yield Daemon(proc, err.name, sim_id)
    finally:
        procs.stop(proc, kill=True)
        err.close()
        os.unlink(err.name)


@pytest.fixture
def url():
    return bus_url()


def client(url, sim_id="test-sim"):
    from simbus import Bus, SimClient
    c = SimClient(Bus(url), sim_id)
    c.wait_info()
    return c


def wait_for(pred, timeout_s=10.0, what="condition"):
    t_end = time.time() + timeout_s
    while time.time() < t_end:
        if pred():
            return True
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")
