"""--answer initial|switched: a policy process drives an episode until the switch, the expert after it."""
import subprocess
import sys
import time
from contextlib import ExitStack, contextmanager

import pytest
from conftest import ROOT, TASKS, client, sim_daemon

from cli import UserError
from simbus import answers


@contextmanager
def proc(*cmd):
    p = subprocess.Popen([sys.executable, *map(str, cmd)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield p
    finally:
        p.kill()
        p.wait()


def policy(url, answer):
    return proc(ROOT / "tools" / "serve_policy.py", "--lcm-url", url, "--checkpoint", ROOT / "ckpt" / "base" / "policy",
                "--answer", answer)


def expert(url, answer):
    return proc(ROOT / "tools" / "expert.py", "--lcm-url", url, "--answer", answer)


def run_until(c, step, timeout_s):
    """Latest observation once the env reaches `step` (or the newest one after timeout_s)."""
    t_end = time.time() + timeout_s
    while time.time() < t_end and not ((o := c.obs.get(0)) is not None and (o.step >= step or o.episode_over)):
        c.bus.handle(0.05)
    return c.obs[0]


def episode(url, responders, k=20, until=60, timeout_s=6.0):
    """Reset, switch at k, run; returns the step reached and the instruction in force."""
    with ExitStack() as st:
        for r in responders:
            st.enter_context(r)
        c = client(url)
        c.reset(0, seed=3, instruction=TASKS[3])
        c.instruct(TASKS[9], env=0, apply_at_step=k)
        o = run_until(c, until, timeout_s)
        return o.step, o.instruction


def test_policy_before_the_switch_expert_after(url):
    with sim_daemon(url, "--envs", 1):
        step, ins = episode(url, [policy(url, "initial"), expert(url, "switched")])
        assert step >= 60 and ins == TASKS[9]                   # both halves were answered
        step, ins = episode(url, [policy(url, "initial")])
        assert step == 20 and ins == TASKS[9]                   # nobody answers after the switch: lock-step waits
        step, _ = episode(url, [expert(url, "switched")], timeout_s=3.0)
        assert step == 0                                        # nobody answers before it


def test_bad_mode_is_a_clear_error():
    with pytest.raises(UserError, match="--answer 'later': want all, initial or switched"):
        answers("later", None)
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "expert.py"), "--answer", "later", "--lcm-url", "memq://"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode != 0 and r.stderr.strip().splitlines()[-1] == "error: --answer 'later': want all, initial or switched"
