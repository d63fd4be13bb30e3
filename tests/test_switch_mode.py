"""Switch modes: instruction2_t FINISH_CHUNK switches the instruction at step k but lets the env execute
its queued actions (the policy infers under the new instruction when the queue runs out); DROP_QUEUE
(and instruction_t) drop them. Hostile instruction2_t bytes are refused without harm; the evaluator and
the injector send the new type with --switch-mode finish, and exactly today's message with drop."""
import json
import random
import struct
import subprocess
import sys
import threading
import time

import lcmlog
import numpy as np
import pytest
from conftest import ROOT, TASKS, client, sim_daemon
from hostile import mutations, sample

import evaluate
from simbus import ACTION, INSTRUCTION, INSTRUCTION2, OBS, Bus, now_us

from resteer import action_chunk_t, event_t, instruction2_t, instruction_t, observation_t

OLD, NEW = TASKS[3], TASKS[7]
CHUNK = np.zeros((10, 7))
CHUNK[:, 0] = 0.02 * (np.arange(10) + 1)   # action i has x = 0.02 (i + 1): its index is visible in last_action
CHUNK[:, 6] = -1


def index_of(o) -> int:
    """Which CHUNK action led to observation o (-1: none)."""
    return int(round(o.last_action[0] / 0.02)) - 1


def instruction2(sim_id, text, at_step, episode=-1, env=0, mode=instruction2_t.FINISH_CHUNK):
    m = instruction2_t()
    m.utime, m.sim_id, m.env_id, m.episode_id = now_us(), sim_id, env, episode
    m.text, m.apply_at_step, m.source, m.queue_at_switch = text, at_step, instruction2_t.OPERATOR, mode
    return m


def by_step(sim):
    """step -> the last observation of env 0 of that step (a re-published step: the last one wins)."""
    seen: dict = {}
    sim.bus.subscribe(OBS, observation_t, lambda ch, o: o.env_id == 0 and seen.__setitem__(o.step, o))
    return seen


def settle(sim, s=0.3):
    t_end = time.time() + s
    while time.time() < t_end:
        sim.bus.handle(0.05)


def run_switch(url, mode):
    """An episode of 10 actions queued at step 0, a switch OLD -> NEW at step 4 in `mode` (None: no switch);
    returns (observations by step, the sim, the step it waits at)."""
    sim = client(url)
    seen = by_step(sim)
    o = sim.reset(0, seed=4, instruction=OLD, step_limit=100)
    if mode is not None:
        sim.bus.publish(INSTRUCTION2, instruction2(sim.sim_id, NEW, 4, o.episode_id, mode=mode))
    sim.send_chunk(o, CHUNK, 10)      # behind the switch on the same socket
    sim.wait(lambda: (n := sim.obs.get(0)) and n.step >= 4 and n.queued_actions == 0, "the queue to run out", 5)
    settle(sim)
    return seen, sim, sim.obs[0].step


def test_finish_keeps_executing_the_queue_and_then_infers_under_the_new_instruction(url):
    with sim_daemon(url):
        ref, _, _ = run_switch(url, None)
    with sim_daemon(url):
        seen, sim, at = run_switch(url, instruction2_t.FINISH_CHUNK)
        assert at == 10, "the env executed all 10 queued actions"
        for s in range(1, 4):
            assert seen[s].instruction == OLD and seen[s].instruction_step == 0
        assert seen[4].instruction == NEW and seen[4].task_index == 7 and seen[4].instruction_step == 4
        assert seen[4].queued_actions == 6                         # the observation of k: nothing asked yet
        for s in range(4, 11):
            assert seen[s].instruction == NEW and seen[s].instruction_step == 4
            assert index_of(seen[s]) == s - 1                      # the old chunk's actions, in order
            assert seen[s].queued_actions == 10 - s
            # the physics is the one without a switch, bit for bit
            assert list(seen[s].joint_pos) == list(ref[s].joint_pos) and seen[s].state.qpos == ref[s].state.qpos
        assert [e.step for e in sim.events if e.type == event_t.INSTRUCTION_APPLIED] == [4]
        assert "finishing 6 queued actions" in [e for e in sim.events if e.type == event_t.INSTRUCTION_APPLIED][0].message
        last = seen[10]
        assert last.queued_actions == 0 and last.instruction == NEW   # the policy is asked under the new one
        # a chunk conditioned on the old instruction is not queued after the switch
        old = observation_t.decode(last.encode())
        old.instruction = OLD
        sim.send_chunk(old, CHUNK, 5)
        settle(sim)
        assert sim.obs[0].step == 10
        n = sim.act(last, CHUNK, 3)
        assert n.step == 13 and n.instruction == NEW and index_of(n) == 2


def test_drop_queue_drops_it_like_instruction_t(url):
    with sim_daemon(url):
        seen, sim, at = run_switch(url, instruction2_t.DROP_QUEUE)
        assert at == 4, "the env waits at the switch step for a chunk under the new instruction"
        assert seen[4].instruction == NEW and seen[4].instruction_step == 4 and seen[4].queued_actions == 0
        assert index_of(seen[4]) == 3 and 5 not in seen
        assert "finishing" not in [e for e in sim.events if e.type == event_t.INSTRUCTION_APPLIED][0].message


def test_finish_now_in_real_time_keeps_the_queue_and_refuses_chunks_from_before_the_switch(url):
    with sim_daemon(url, "--realtime-hz", 20):
        sim = client(url)
        seen = by_step(sim)
        sim.reset(0, seed=4, instruction=OLD, step_limit=1000)
        o = sim.wait(lambda: (m := sim.obs.get(0)) and m.step >= 1 and m, "step 1", 5)
        sim.send_chunk(o, CHUNK, 10)
        sim.wait(lambda: index_of(sim.obs[0]) >= 2, "the chunk to run", 5)
        sim.bus.publish(INSTRUCTION2, instruction2(sim.sim_id, NEW, -1, o.episode_id))
        sw = sim.wait(lambda: (m := sim.obs.get(0)) and m.instruction == NEW and m, "the switch", 5)
        k = sw.step
        assert sw.instruction_step == k and sw.queued_actions > 0      # re-published with the queue it has
        sim.wait(lambda: sim.obs[0].queued_actions == 0 and sim.obs[0].step > k, "the queue to run out", 5)
        settle(sim, 0.2)
        run = [seen[s] for s in sorted(seen) if s > k and index_of(seen[s]) >= 0]
        assert run and [index_of(m) for m in run] == [m.step - 1 - o.step for m in run]   # the old chunk, on time
        assert index_of(run[-1]) == 9 and all(m.instruction == NEW for m in run)
        # late chunks answering steps before the switch: the old instruction, or the new text before k
        before = observation_t.decode(seen[k - 1].encode())
        sim.send_chunk(before, CHUNK, 10)
        before.instruction = NEW
        sim.send_chunk(before, CHUNK, 10)
        settle(sim, 0.4)
        assert all(index_of(seen[s]) == -1 for s in seen if s > run[-1].step), "nothing queued: the env holds still"
        # a same-text finish switch also refuses an answer to a step before it
        sim.bus.publish(INSTRUCTION2, instruction2(sim.sim_id, NEW, -1, o.episode_id))
        again = sim.wait(lambda: (m := sim.obs.get(0)) and m.instruction_step > k and m, "a second switch", 5)
        sim.send_chunk(seen[again.instruction_step - 1], CHUNK, 10)    # same text, a step < instruction_step
        settle(sim, 0.4)
        assert all(index_of(seen[s]) == -1 for s in seen if s >= again.step)


def test_hostile_instruction2_bytes_are_rejected_and_change_nothing(url):
    with sim_daemon(url, "--envs", 2) as d:
        sim = client(url)
        o = sim.reset(0, seed=11, instruction=OLD, step_limit=100)
        o = sim.act(o, CHUNK, 3)
        good = instruction2(d.sim_id, NEW, -1, o.episode_id).encode()
        huge = bytearray(good)
        struct.pack_into(">i", huge, 16, 0x7FFFFFFF)      # sim_id's length, after fingerprint and utime
        empty = bytearray(good)
        struct.pack_into(">i", empty, 16, 0)              # a string length < 1 (no terminator)
        bad = [b"\x01\x02\x03", good[: len(good) // 2], bytes(huge), bytes(empty),
               instruction_t().encode(),                   # another type on this channel
               instruction2(d.sim_id, NEW, -1, mode=2).encode(),          # bad enum values
               instruction2(d.sim_id, NEW, -1, mode=-1).encode(),
               instruction2(d.sim_id, "fly to the moon", -1).encode(),    # unknown instruction
               instruction2(d.sim_id, NEW, -1, env=99).encode(),          # no such env
               instruction2(d.sim_id, NEW, 0, o.episode_id).encode(),     # step already passed
               instruction2(d.sim_id, NEW, -5).encode(),                  # apply_at_step < -1
               instruction2(d.sim_id, NEW, -1, env=1).encode(),           # env 1 not running
               instruction2(d.sim_id, NEW, -1, episode=12345).encode()]   # not its episode
        n0, lines0 = len(sim.events), len(d.stderr_lines())
        for data in bad:
            sim.bus.lc.publish(INSTRUCTION2, data)
        rejected = lambda: [e for e in sim.events[n0:] if e.type == event_t.REJECTED_INPUT]  # noqa: E731
        sim.wait(lambda: len(rejected()) >= len(bad), "rejections", 10)
        settle(sim)
        assert len(rejected()) == len(bad) and all(e.message.startswith(INSTRUCTION2 + ": ") for e in rejected())
        assert any("queue_at_switch must be 0 (DROP_QUEUE) or 1 (FINISH_CHUNK), got 2" in e.message for e in rejected())
        assert len([ln for ln in d.stderr_lines()[lines0:] if "rejected" in ln]) == len(bad)
        # byte-level mutations of a sample (another sim's id: whatever decodes is not for us)
        rng = random.Random(0)
        m = sample(instruction2_t, rng)
        m.sim_id = "fuzz-elsewhere"
        for data in mutations(m.encode(), rng):
            sim.bus.lc.publish(INSTRUCTION2, data)
        info0 = sim.info.rejected_messages
        time.sleep(1.2)
        sim.info = None
        info = sim.wait_info()
        assert d.proc.poll() is None, "daemon died"
        assert info.rejected_messages > info0
        assert [e for e in sim.events if e.type == event_t.INSTRUCTION_APPLIED] == []
        n = sim.obs[0]
        assert (n.step, n.instruction, n.queued_actions) == (3, OLD, 0), "nothing changed"
        assert sim.act(n, CHUNK, 2).step == 5, "and the env still runs"


# ------------------------------------------------------------------ the evaluator and the injector

MARK = {OLD: 0.1, NEW: 0.2}   # the fake policy's action[1] says which instruction a chunk was computed under


def fake_policy(url, stop, n_execute=7):
    """Answers every observation that asks (queue empty) with a 10-action chunk, 7 executed."""
    bus = Bus(url)

    def on_obs(ch, o):
        if o.queued_actions or o.episode_over:
            return
        a = action_chunk_t()
        a.utime, a.sim_id, a.env_id, a.episode_id, a.obs_step = now_us(), o.sim_id, o.env_id, o.episode_id, o.step
        a.instruction, a.action_space, a.horizon, a.dim, a.n_execute = o.instruction, 0, 10, 7, n_execute
        a.actions = [[0.0, MARK.get(o.instruction, 0.0), 0, 0, 0, 0, -1]] * 10
        bus.publish(ACTION, a)
    bus.subscribe(OBS, observation_t, on_obs)
    while not stop.is_set():
        bus.handle(0.05)


def test_evaluate_switch_mode_finish_runs_a_tiny_grid(tmp_path):
    from conftest import bus_url
    url = bus_url()
    grid = dict(sources="3", targets="7", switch_steps="0:20:10", step_limit=24, repeats=1, discover_s=1.5,
                sim_timeout_s=2.0, stall_timeout_s=20.0, lcm_url=url)
    stop = threading.Event()
    with sim_daemon(url, "--envs", 2):
        t = threading.Thread(target=fake_policy, args=(url, stop), daemon=True)
        t.start()
        try:
            outs = {}
            for mode in ("drop", "finish"):
                out = tmp_path / mode
                a = evaluate.Args(out=str(out), record=str(tmp_path / f"rec_{mode}"), switch_mode=mode, **grid)
                assert evaluate.main(a) == 0
                outs[mode] = json.loads((out / "summary.json").read_text())
            with pytest.raises(evaluate.UserError, match="other settings"):   # no resume across modes
                evaluate.main(evaluate.Args(out=str(tmp_path / "drop"), switch_mode="finish", **grid))
        finally:
            stop.set()
            t.join(5)
    assert "switch_mode" not in outs["drop"]["config"] and outs["finish"]["config"]["switch_mode"] == "finish"
    assert outs["drop"]["provenance"]["protocol"] == outs["finish"]["provenance"]["protocol"] == "custom"
    assert outs["finish"]["num_rollouts"] == outs["drop"]["num_rollouts"] == 2
    for mode in ("drop", "finish"):
        log = tmp_path / f"rec_{mode}" / evaluate.record_name((3, 7, 10, 0))
        msgs = [(ev.channel, ev.data) for ev in lcmlog.read(str(log))]
        sw = [(ch, data) for ch, data in msgs if ch in (INSTRUCTION, INSTRUCTION2)]
        assert [ch for ch, _ in sw] == [INSTRUCTION if mode == "drop" else INSTRUCTION2]   # the log keeps the switch
        m = (instruction_t if mode == "drop" else instruction2_t).decode(sw[0][1])
        assert (m.text, m.apply_at_step, m.source) == (NEW, 10, instruction_t.EVALUATOR)
        if mode == "finish":
            assert m.queue_at_switch == instruction2_t.FINISH_CHUNK
        obs = {}
        for ch, data in msgs:
            if ch == OBS:
                o = observation_t.decode(data)
                obs[o.step] = o
        assert obs[10].instruction == NEW and obs[10].instruction_step == 10
        # chunks at steps 0 and 7 (n_execute 7): at k = 10 four actions of the old one are still queued
        marks = [round(obs[s].last_action[1], 6) for s in range(11, 16)]   # float32 in the chunk
        if mode == "drop":
            assert obs[10].queued_actions == 0 and marks == [MARK[NEW]] * 5
        else:
            assert obs[10].queued_actions == 4 and obs[14].queued_actions == 0
            assert marks == [MARK[OLD]] * 4 + [MARK[NEW]]


def test_inject_switch_mode_finish_sends_instruction2_t():
    from conftest import bus_url
    url = bus_url()
    inject = [sys.executable, str(ROOT / "tools" / "inject.py"), "--lcm-url", url, "--sim-id", "test-sim",
              "--env", "0", "--confirm-s", "1"]
    with sim_daemon(url, "--info-hz", 10):
        sim = client(url)
        got = []
        sim.bus.subscribe(INSTRUCTION, instruction_t, lambda ch, m: got.append((ch, m)))
        sim.bus.subscribe(INSTRUCTION2, instruction2_t, lambda ch, m: got.append((ch, m)))
        o = sim.reset(0, seed=4, instruction=OLD, step_limit=100)
        o = sim.act(o, CHUNK, 2)
        results = []
        for mode in ("finish", "drop"):
            results.append(subprocess.run(inject + ["turn_on_stove", "--switch-mode", mode],
                                          capture_output=True, text=True, timeout=30))
            settle(sim, 0.2)
        bad = subprocess.run(inject + ["turn_on_stove", "--switch-mode", "keep"], capture_output=True, text=True,
                             timeout=30)
    for r in results:
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout) == dict(sim_id="test-sim", env=0, step=2, instruction="turn on the stove")
    assert [(ch, type(m).__name__) for ch, m in got] == [(INSTRUCTION2, "instruction2_t"), (INSTRUCTION, "instruction_t")]
    assert got[0][1].queue_at_switch == instruction2_t.FINISH_CHUNK and got[0][1].apply_at_step == -1
    assert bad.returncode != 0 and "--switch-mode 'keep'" in bad.stderr
