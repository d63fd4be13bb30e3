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
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT / "build" / "lcmgen" / "python"))
import waypoints  # noqa: E402
SIM = ROOT / "build" / "resteer-sim"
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
    proc = subprocess.Popen([str(SIM), "--lcm-url", url, "--sim-id", sim_id, *map(str, args)],
                            stdout=subprocess.DEVNULL, stderr=err)
    try:
        yield Daemon(proc, err.name, sim_id)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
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
