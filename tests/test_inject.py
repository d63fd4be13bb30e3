"""The instruction injector against the real daemon and the scripted expert as the policy: interactive
steering typed into tmux, schedule step and predicate triggers, refusal of unknown instructions."""
import json
import os
import re
import select
import shlex
import shutil
import subprocess
import sys
import time
from contextlib import contextmanager

import numpy as np
import pytest
from conftest import ROOT, TASKS, bus_url, client, sim_daemon, wait_for

from expert import Expert
from simbus import INSTRUCTION, OBS

from resteer import instruction_t, observation_t

INJECT = [sys.executable, str(ROOT / "tools" / "inject.py")]
DRAWER, BOWL, STOVE = (TASKS.index(t) for t in ("open the middle drawer of the cabinet",
                                                 "put the bowl on the plate", "turn on the stove"))


@contextmanager
def expert(url):
    p = subprocess.Popen([sys.executable, str(ROOT / "tools" / "expert.py"), "--lcm-url", url],
                         stderr=subprocess.DEVNULL)
    try:
        yield p
    finally:
        p.kill()
        p.wait()


def record(sim, channel=OBS, lcm_type=observation_t):
    """Every message of env 0 on channel, in arrival order (filled while sim.wait pumps the bus)."""
    seen = []
    sim.bus.subscribe(channel, lcm_type, lambda ch, m: m.env_id in (0, -1) and seen.append(m))
    return seen


def checked_switch(seen, new, realtime=False):
    """The step k at which `new` came into force, checking the switch rule on the observations:
    every step < k carries the old instruction, the (re-published) observation of step k the new one
    with instruction_step k and an empty queue, and the next step too; its action was computed
    under the new instruction (the old queue was dropped). In real time a chunk that arrives after
    the control period leaves stall steps first (the arm held: no motion), then that action."""
    i = next(i for i, o in enumerate(seen) if o.instruction == new)
    k = seen[i].step
    assert seen[i].instruction_step == k and seen[i].queued_actions == 0
    assert all(o.instruction != new and o.step <= k for o in seen[:i])
    after = [o for o in seen[i:] if o.instruction_step == k]
    assert after[-1].step > k and all(o.instruction == new for o in after)
    nxt = next(o for o in after if o.step == k + 1)
    while realtime and not any(nxt.last_action[:6]):     # a stall: the next executed action is the first
        nxt = next(o for o in after if o.step == nxt.step + 1)
    expected = Expert().chunk_for(seen[i]).actions[0]  # a fresh script, as the expert starts on a switch
    assert np.allclose(nxt.last_action, expected, atol=1e-6), (nxt.last_action, expected)
    return k


def start_schedule(url, path, entries):
    path.write_text(json.dumps(entries))
    p = subprocess.Popen(INJECT + ["--schedule", str(path), "--lcm-url", url, "--sim-id", "test-sim",
                                   "--env", "0", "--timeout-s", "20"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    r, _, _ = select.select([p.stderr], [], [], 10)
    assert r and "following test-sim/0 through" in p.stderr.readline()
    return p


def finish(p):
    out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    return [json.loads(x) for x in out.splitlines()]


def test_schedule_step_trigger_fires_exactly_at_the_step(tmp_path):
    url = bus_url()
    with sim_daemon(url, "--info-hz", 10), expert(url):
        sim = client(url)
        seen = record(sim)
        p = start_schedule(url, tmp_path / "s.json", [{"instruction": "turn_on_stove", "at_step": 40}])
        sim.reset(0, seed=5, instruction=TASKS[BOWL], step_limit=60)
        sim.wait(lambda: seen and seen[-1].episode_over, "the episode to end", 20)
        fired = finish(p)
    assert [(f["entry"], f["env"], f["step"], f["trigger_step"], f["instruction"]) for f in fired] == \
        [(0, 0, 40, 40, TASKS[STOVE])]
    assert checked_switch(seen, TASKS[STOVE]) == 40


def test_schedule_predicate_trigger_fires_at_the_first_step_it_holds(tmp_path):
    """Chain: open the middle drawer, then (when it is open) put the bowl on the plate. Real-time mode
    (50 Hz): the injector has one control period to answer, so the switch lands exactly at the step s
    where the drawer predicate first held (s's observation is re-published under the new instruction).
    In lock-step it races the expert's chunk for s and lands at s+1 or later (see tools/inject.py)."""
    url = bus_url()
    with sim_daemon(url, "--info-hz", 10, "--realtime-hz", 50), expert(url):
        sim = client(url)
        seen = record(sim)
        p = start_schedule(url, tmp_path / "chain.json", [
            {"instruction": TASKS[DRAWER]},                                     # at once
            {"instruction": TASKS[BOWL], "when": "open_middle_drawer"}])       # when the drawer is open
        sim.reset(0, seed=3, instruction=TASKS[STOVE], step_limit=300, stop_on_success=TASKS[BOWL])
        sim.wait(lambda: seen and seen[-1].episode_over, "the episode to end", 30)
        fired = finish(p)
    k0 = checked_switch(seen, TASKS[DRAWER], realtime=True)
    k1 = checked_switch(seen, TASKS[BOWL], realtime=True)
    assert [(f["entry"], f["instruction"]) for f in fired] == [(0, TASKS[DRAWER]), (1, TASKS[BOWL])]
    assert [f["step"] for f in fired] == [k0, k1] and fired[0]["trigger_step"] == k0 <= 1
    # the drawer predicate first held at s (first_success_step under the drawer instruction) ...
    drawer_obs = [o for o in seen if o.instruction == TASKS[DRAWER]]
    s = next(o.step for o in drawer_obs if o.task_success[DRAWER] and o.step > k0)
    assert all(o.first_success_step[DRAWER] in (-1, s) for o in drawer_obs)
    assert fired[1]["trigger_step"] == s and k1 == s, (s, k1)
    # ... and the expert then puts the bowl on the plate: the episode stops on that success
    last = seen[-1]
    assert last.instruction == TASKS[BOWL] and last.first_success_step[BOWL] > k1
    assert last.task_success[BOWL] and last.step < 300


@pytest.mark.parametrize("first, then", [("put_bowl_on_plate", "turn_on_stove"),
                                         ("open_middle_drawer", "turn_on_stove")])
def test_when_chain_completes_with_the_expert(tmp_path, first, then):
    """A `when:` chain the expert must finish from a non-initial state: after the bowl is set on the plate
    (fingers still on its rim) or the drawer pulled open (fingers hooked behind the handle), the stove
    script first lets go and backs off upward (waypoints.disengage_phases), then turns the knob. Lock-step."""
    from waypoints import TASKS as NAMED
    url, a, b = bus_url(), TASKS.index(NAMED[first]), TASKS.index(NAMED[then])
    with sim_daemon(url, "--info-hz", 10), expert(url):
        sim = client(url)
        seen = record(sim)
        p = start_schedule(url, tmp_path / "chain.json", [{"instruction": then, "when": first}])
        sim.reset(0, seed=1, instruction=TASKS[a], step_limit=300, stop_on_success=TASKS[b])
        sim.wait(lambda: seen and seen[-1].episode_over, "the episode to end", 40)
        fired = finish(p)
    assert [(f["entry"], f["instruction"]) for f in fired] == [(0, TASKS[b])]
    assert fired[0]["step"] - fired[0]["trigger_step"] in (0, 1, 2)
    last = seen[-1]
    assert last.instruction == TASKS[b] and last.task_success[b] and last.step < 300, \
        f"knob at {dict(zip(last.fixture_joint_names, last.fixture_joint_pos))}"
    assert last.first_success_step[a] >= 0


def test_at_step_prints_its_confirmation_when_applied():
    """The episode is held at its start (lock-step, no policy yet) until the injector has published the
    switch (its "waiting for step" line), then the expert runs it: with the expert started first, an
    80-step episode (~1-2 s) could pass step 60 or end before a slow-starting injector looked for it."""
    url = bus_url()
    with sim_daemon(url, "--info-hz", 10):
        sim = client(url)
        seen = record(sim)
        sim.reset(0, seed=4, instruction=TASKS[BOWL], step_limit=80)   # no policy: it waits at its start
        p = subprocess.Popen(INJECT + ["turn_on_stove", "--lcm-url", url, "--sim-id", "test-sim", "--env", "0",
                                       "--at-step", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            r, _, _ = select.select([p.stderr], [], [], 20)
            line = p.stderr.readline() if r else ""
            assert line.startswith("inject: waiting for step 60 on test-sim/0"), line + p.stderr.read()
            with expert(url):
                out, err = p.communicate(timeout=30)
                sim.wait(lambda: seen and seen[-1].episode_over, "the episode to end", 20)
        finally:
            p.kill()
            p.wait()
    assert p.returncode == 0, err
    assert [json.loads(x) for x in out.splitlines()] == [
        dict(sim_id="test-sim", env=0, step=60, instruction=TASKS[STOVE])]
    assert checked_switch(seen, TASKS[STOVE]) == 60


def test_no_running_episode_says_how_to_start_one(tmp_path):
    url = bus_url()
    with sim_daemon(url, "--info-hz", 10):
        sim = client(url)
        sent = record(sim, INSTRUCTION, instruction_t)
        for extra in ([], ["--at-step", "5"]):
            r = subprocess.run(INJECT + ["turn_on_stove", "--lcm-url", url, "--sim-id", "test-sim", "--env", "0",
                                         *extra], capture_output=True, text=True, timeout=20)
            assert r.returncode == 1 and r.stdout == ""
            assert r.stderr.startswith("error: no running episode on sim test-sim env 0: start one, e.g. "
                                       "tools/record_episode.py"), r.stderr
            assert "tools/evaluate.py" in r.stderr and len(r.stderr.splitlines()) == 1
        sim.bus.handle(0.2)
    assert sent == [], "nothing is published without a running episode"


def test_unknown_instruction_refused_before_publishing(tmp_path):
    url = bus_url()
    with sim_daemon(url, "--info-hz", 10):
        sim = client(url)
        sent = record(sim, INSTRUCTION, instruction_t)
        base = INJECT + ["--lcm-url", url, "--sim-id", "test-sim", "--confirm-s", "0.1"]
        bad = subprocess.run(base + ["fly to the moon"], capture_output=True, text=True, timeout=20)
        (tmp_path / "s.json").write_text(json.dumps([{"instruction": "turn_on_stove", "when": "fly"}]))
        bad_schedule = subprocess.run(base + ["--schedule", str(tmp_path / "s.json"), "--env", "0"],
                                      capture_output=True, text=True, timeout=20)
        sim.reset(0, seed=1, instruction=TASKS[DRAWER], step_limit=50)   # a running episode (no policy: it waits)
        good = subprocess.run(base + ["put the bowl on the plate"], capture_output=True, text=True, timeout=20)
        t_end = time.time() + 0.5
        while time.time() < t_end:
            sim.bus.handle(0.05)
    for r, what in ((bad, "instruction 'fly to the moon'"), (bad_schedule, "task 'fly'")):
        assert r.returncode != 0 and r.stdout == ""
        lines = r.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and f"unknown {what}" in lines[0], r.stderr
        assert all(repr(t) in lines[0] for t in TASKS), "the refusal lists the known instructions"
    # the positive control: the same harness sees the one known instruction published
    assert good.returncode == 0, good.stderr
    assert [(m.sim_id, m.env_id, m.text, m.apply_at_step) for m in sent] == \
        [("test-sim", -1, "put the bowl on the plate", -1)]


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux not installed (make deps)")
def test_interactive_in_tmux_switches_at_the_next_step(tmp_path):
    url, sock, rc_file = bus_url(), str(tmp_path / "tmux.sock"), tmp_path / "rc"  # a private tmux server
    env = {k: v for k, v in os.environ.items() if k not in ("TMUX", "TMUX_PANE")}

    def tmux(*a):  # the server is started from here, so it runs inside this test's network namespace
        return subprocess.run(["tmux", "-S", sock, *a], capture_output=True, text=True, env=env,
                              timeout=10, check=True).stdout

    def pane():
        return tmux("capture-pane", "-p", "-J", "-t", "inj")

    def shown_step():
        m = re.findall(r"step (\d+)/300", pane())
        return int(m[-1]) if m else -1

    with sim_daemon(url, "--realtime-hz", 20, "--info-hz", 10), expert(url):
        sim = client(url)
        seen, sent = record(sim), record(sim, INSTRUCTION, instruction_t)
        sim.reset(0, seed=2, instruction=TASKS[BOWL], step_limit=300)
        cmd = shlex.join(INJECT + ["--interactive", "--lcm-url", url, "--sim-id", "test-sim", "--env", "0"])
        try:
            tmux("new-session", "-d", "-x", "200", "-y", "50", "-s", "inj", f"{cmd}; echo $? > {rc_file}")
            wait_for(lambda: shown_step() > 0, 10, "the status line")
            s0 = shown_step()
            wait_for(lambda: shown_step() > s0, 5, "the status line to follow the steps")
            tmux("send-keys", "-t", "inj", "fly to the moon", "Enter")
            wait_for(lambda: "error: unknown instruction 'fly to the moon'; known: 0 'open the middle drawer"
                     in pane(), 5, "the refusal")
            tmux("send-keys", "-t", "inj", str(STOVE), "Enter")   # a task number picks that task
            sim.wait(lambda: any(o.instruction == TASKS[STOVE] for o in seen), "the switch", 5)
            k = next(o.step for o in seen if o.instruction == TASKS[STOVE])
            sim.wait(lambda: seen[-1].step >= k + 2, "two more steps", 5)
            wait_for(lambda: f"step {k}: switched to 'turn on the stove'" in pane(), 5, "the history line")
            wait_for(lambda: f"'turn on the stove' since step {k}]" in pane(), 5, "the status line")
            tmux("send-keys", "-t", "inj", "quit", "Enter")
            wait_for(lambda: rc_file.exists() and rc_file.read_text().strip(), 5, "the injector to exit")
        finally:
            subprocess.run(["tmux", "-S", sock, "kill-server"], capture_output=True, env=env)
    assert rc_file.read_text().strip() == "0"
    assert checked_switch(seen, TASKS[STOVE], realtime=True) == k
    assert [(m.text, m.env_id, m.apply_at_step, m.source) for m in sent] == \
        [(TASKS[STOVE], 0, -1, instruction_t.OPERATOR)], "the unknown instruction was never published"


def test_bad_schedule_files_get_one_clear_error(tmp_path):
    import inject
    from cli import UserError
    from waypoints import TASKS as NAMED
    from resteer import sim_info_t
    info = sim_info_t()
    info.sim_id, info.n_tasks = "s", len(NAMED)
    info.task_names, info.task_instructions = list(NAMED), list(NAMED.values())
    good = [{"instruction": "3"}, {"instruction": "turn_on_stove", "when": TASKS[BOWL]},
            {"instruction": TASKS[DRAWER], "at_step": 7}]
    (tmp_path / "good.json").write_text(json.dumps(good))
    assert inject.load_schedule(str(tmp_path / "good.json"), {"s": info}) == {"s": [
        (TASKS[BOWL], None, None), (TASKS[STOVE], None, BOWL), (TASKS[DRAWER], 7, None)]}
    for bad, why in (("{", "Expecting"), ("[]", "non-empty JSON list"), ('{"instruction": "3"}', "non-empty JSON list"),
                     ('[{"instruction": "3", "at_step": 2, "when": "3"}]', "entry 0: want"),
                     ('[{"instruction": "3", "at_step": -2}]', "entry 0: want"),
                     ('[{"instruction": "3"}, {"text": "3"}]', "entry 1: want"),
                     ('[{"instruction": "3", "at_step": 1.5}]', "entry 0: want"),
                     ('[{"instruction": "fly"}]', "unknown instruction 'fly'")):
        (tmp_path / "bad.json").write_text(bad)
        with pytest.raises(UserError, match=why):
            inject.load_schedule(str(tmp_path / "bad.json"), {"s": info})
