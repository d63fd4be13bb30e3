r"""Starting and stopping the sim daemon and the policy process (the one place that spells their commands).

    import procs
    url = procs.private_url()                        # a multicast port that never leaves this host
    with procs.running(procs.start_sim(url, sim_id="demo", envs=4, threads=1, stderr=subprocess.DEVNULL)), \
         procs.running(procs.start_policy(url, "ckpt/base/policy", gather_ms=10)):
        ...                                          # talk to both over LCM (simbus.py)

start_sim / start_policy return the subprocess.Popen; stdout and stderr are inherited unless given
(a file, subprocess.DEVNULL, ...), other keywords go to Popen (cwd=, env=). stop() ends one: terminate,
wait, kill if it does not exit in time (kill=True: kill at once). Both die with the process that
started them (PR_SET_PDEATHSIG), so a parent killed with SIGKILL leaves nothing behind on its bus. Waiting until the process is
ready is the caller's business (SimClient.wait_info, compare_policies.wait_policy).
"""
from __future__ import annotations

import os
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "build" / "resteer-sim"
SERVE_POLICY = ROOT / "tools" / "serve_policy.py"


def private_url(base: int = 7000, span: int = 900) -> str:
    """A udpm URL on port base + pid % span, ttl=0: multicast that is never routed off this host."""
    return f"udpm://239.255.76.67:{base + os.getpid() % span}?ttl=0"


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the process that started it dies (even by SIGKILL), so a
    killed evaluation or shard leaves no sim or policy behind on its bus (Linux prctl PR_SET_PDEATHSIG)."""
    try:
        import ctypes
        import signal
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)   # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):   # not Linux: children outlive a killed parent, as before
        pass


def _popen(cmd: list[str], **kw) -> subprocess.Popen:
    kw.setdefault("preexec_fn", _die_with_parent)
    return subprocess.Popen(cmd, **kw)


def _opt(flag: str, value) -> list[str]:
    return [] if value is None else [flag, str(value)]


def start_sim(url: str, *, sim_id: str | None = None, envs: int | None = None, threads: int | None = None,
              scene: str | None = None, extra=(), stdout=None, stderr=None, **popen_kw) -> subprocess.Popen:
    """build/resteer-sim on `url`; options left at None are the daemon's defaults; extra: more arguments."""
    cmd = [str(SIM), "--lcm-url", url, *_opt("--sim-id", sim_id), *_opt("--envs", envs),
           *_opt("--threads", threads), *_opt("--scene", scene), *map(str, extra)]
    return _popen(cmd, stdout=stdout, stderr=stderr, **popen_kw)


def start_policy(url: str, checkpoint: str, *, threads: int | None = None, gather_ms: int | None = None,
                 extra=(), stdout=None, stderr=None, **popen_kw) -> subprocess.Popen:
    """tools/serve_policy.py --checkpoint on `url` (this Python); extra: more arguments."""
    cmd = [sys.executable, str(SERVE_POLICY), "--lcm-url", url, "--checkpoint", str(checkpoint),
           *_opt("--threads", threads), *_opt("--gather-ms", gather_ms), *map(str, extra)]
    return _popen(cmd, stdout=stdout, stderr=stderr, **popen_kw)


def stop(proc: subprocess.Popen | None, timeout_s: float = 10.0, *, kill: bool = False) -> int | None:
    """Ends proc (None: nothing): SIGTERM, wait up to timeout_s, then SIGKILL; kill=True: SIGKILL at once.
    Returns its exit code."""
    if proc is None:
        return None
    if proc.poll() is None:
        if kill:
            proc.kill()
        else:
            proc.terminate()
            try:
                return proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
    return proc.wait()


@contextmanager
def running(proc: subprocess.Popen | None, timeout_s: float = 10.0, *, kill: bool = False):
    """Yields proc and stop()s it on the way out, however the block ends."""
    try:
        yield proc
    finally:
        stop(proc, timeout_s, kill=kill)
