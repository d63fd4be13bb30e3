"""Hostile and bad input to the Python tools: no single message takes a process down, and nothing
another sender does changes an evaluation's result.

- simbus.Bus: undecodable messages and failing handlers are counted, warned about (rate-limited)
  and survived; deliberate stops (UserError, KeyboardInterrupt) still propagate.
- serve_policy: observations whose nested physics_state_t is truncated or has absurd lengths
  leave it alive and answering.
- evaluate: rejections of other senders' messages, forged heartbeats of a real sim id, impossible
  EPISODE_END events and junk observations change no result; with no policy it says so within
  ~12 s and --give-up-s ends it with one error line, without burning --max-attempts.
"""
import json
import math
import signal
import struct
import subprocess
import sys
import threading
import time

import lcm
import pytest
from conftest import ROOT, TASKS, bus_url, client, sim_daemon, wait_for

import evaluate
from cli import UserError
from simbus import ACTION, EVENT, OBS, SIM_INFO, BadMessage, Bus, decode, peek_observation

from resteer import action_chunk_t, event_t, observation_t, sim_info_t

PY = sys.executable


# ------------------------------------------------------------------ the bus's one safe path
def drain(bus):
    while bus.handle(0.01):
        pass


def nested_bad(o) -> list:
    """Encodings of observation o with a valid fingerprint and header whose nested physics_state_t
    is truncated or claims absurd array lengths (the struct.error that killed serve_policy)."""
    data, st = o.encode(), o.state
    at = len(data) - len(st.encode()) + 8   # the nested state has no fingerprint of its own
    nq = at + 16                            # after utime, time_s
    nv = nq + 4 + 8 * st.nq
    nu = nv + 4 + 16 * st.nv
    na = nu + 4 + 8 * st.nu
    nmocap = na + 4 + 8 * st.na
    out = [data[:at], data[:at + 10], data[:nq + 4], data[:-9]]          # truncated in the state
    for off, values in ((nq, (0x7FFFFFFF, -1, -(2**31), 1 << 20)), (nv, (0x7FFFFFFF, -5)), (nu, (1 << 30,)),
                        (na, (0x7FFFFFFF,)), (nmocap, (0x7FFFFFFF, 1 << 20))):   # absurd lengths
        out += [data[:off] + struct.pack(">i", n) + data[off + 4:] for n in values]
    return out


def test_bus_counts_bad_messages_and_failing_handlers_and_goes_on(capsys):
    bus = Bus("memq://")
    got, raw = [], []
    bus.subscribe("T", observation_t, lambda ch, m: got.append(m))
    bus.subscribe_raw("R", lambda ch, d: raw.append(decode(observation_t, d)))

    def boom(ch, m):
        raise RuntimeError("handler bug")
    bus.subscribe("H", observation_t, boom)
    bus.lc.subscribe("L", lambda ch, d: 1 / 0)        # direct lc subscriptions are guarded too

    o = observation_t()
    o.sim_id, o.instruction = "s", TASKS[0]
    good = o.encode()
    bad = nested_bad(o) + [b"", b"\x00", good[:20], b"x" * 5000]
    for d in bad:
        with pytest.raises(BadMessage):
            decode(observation_t, d)
    for _ in range(3):
        for d in bad:
            bus.lc.publish("T", d)
            bus.lc.publish("R", d)
    bus.lc.publish("T", good)
    bus.lc.publish("R", good)
    for _ in range(7):
        bus.lc.publish("H", good)
    bus.lc.publish("L", b"1")
    drain(bus)
    assert len(got) == 1 and len(raw) == 1
    assert bus.decode_errors == 2 * 3 * len(bad) and bus.handler_errors == 7 + 1
    err = capsys.readouterr().err.splitlines()
    per = {ch: [ln for ln in err if ln.startswith(f"warning: {ch}: ")] for ch in "TRHL"}
    assert [len(per[ch]) for ch in "TRHL"] == [5, 5, 5, 1], err          # rate-limited: the first 5
    assert "every 1000th" in per["T"][-1] and "RuntimeError: handler bug" in per["H"][0]
    assert bus.error_counts() == f"{2 * 3 * len(bad)} undecodable messages, 8 handler errors"

    # deliberate stops propagate: a tool's fatal UserError, ^C
    bus.subscribe_raw("U", lambda ch, d: (_ for _ in ()).throw(UserError("fatal on purpose")))
    bus.subscribe_raw("K", lambda ch, d: (_ for _ in ()).throw(KeyboardInterrupt()))
    bus.lc.publish("U", b"1")
    with pytest.raises(UserError):
        drain(bus)
    bus.lc.publish("K", b"1")
    with pytest.raises(KeyboardInterrupt):
        drain(bus)
    # many more: every 1000th is said, with the count
    for _ in range(2000):
        bus.lc.publish("T", b"\x00")
    drain(bus)
    err = capsys.readouterr().err
    assert err.count("warning: T:") == 2 and "so far)" in err


def test_peek_refuses_nested_junk_only_at_full_decode():
    o = observation_t()
    o.sim_id, o.instruction, o.queued_actions = "s", TASKS[0], 0
    data = o.encode()
    for d in nested_bad(o):
        assert peek_observation(d)[0] == "s"         # the header is intact...
        with pytest.raises(BadMessage):
            decode(observation_t, d)                 # ...the nested state is not
    neg = data[:16] + struct.pack(">i", -7) + data[20:]   # a negative string length
    with pytest.raises(ValueError):
        peek_observation(neg)


# ------------------------------------------------------------------ serve_policy stays up
def start_policy(url, err_path, *extra):
    return subprocess.Popen([PY, str(ROOT / "tools" / "serve_policy.py"), "--lcm-url", url,
                             "--checkpoint", str(ROOT / "ckpt" / "base" / "policy"), *extra],
                            stdout=subprocess.DEVNULL, stderr=open(err_path, "w"))


def test_serve_policy_survives_nested_truncated_observations(url, tmp_path):
    err = tmp_path / "policy.stderr"
    with sim_daemon(url, "--envs", 2) as d:
        sim = client(url)
        pol = start_policy(url, err)
        try:
            wait_for(lambda: "serving" in err.read_text(), 30, "the policy to start")
            o = sim.reset(0, seed=4, instruction=TASKS[3], step_limit=60, episode_id=1)
            assert o.queued_actions == 0 and not o.episode_over
            bad = nested_bad(o)
            for data in bad:
                with pytest.raises(BadMessage):
                    decode(observation_t, data)
            errors = []
            sim.bus.subscribe(EVENT, event_t, lambda ch, e: e.sim_id == "policy" and errors.append(e))
            for _ in range(10):   # paced: a UDP burst must not overflow anyone's socket buffer
                for data in bad:
                    sim.bus.lc.publish(OBS, data)
                t_end = time.time() + 0.1
                while time.time() < t_end:
                    sim.bus.handle(0.01)
            # still alive and still answering: a new episode is driven by the policy
            o = sim.reset(1, seed=5, instruction=TASKS[3], step_limit=60, episode_id=2)
            sim.wait(lambda: (n := sim.obs.get(1)) is not None and n.episode_id == 2 and n.step >= 10,
                     "the policy to drive env 1", timeout_s=30)
            assert pol.poll() is None, err.read_text()
            sim.wait(lambda: len(errors) >= 5, "the policy's ERROR events", timeout_s=5)
            pol.send_signal(signal.SIGTERM)            # the exit line gives the counts
            assert pol.wait(10) == 0
        finally:
            if pol.poll() is None:
                pol.kill()
                pol.wait()
        assert d.proc.poll() is None
    lines = err.read_text().splitlines()
    warn = [ln for ln in lines if ln.startswith(f"warning: {OBS}: cannot decode")]
    assert len(warn) == 5 and "every 1000th" in warn[-1], lines   # 90 bad messages, 5 lines
    assert len(errors) == 5                                        # one ERROR event per warning
    assert "Traceback" not in err.read_text()
    last = lines[-1]
    assert last.startswith("policy: ") and f"{10 * len(bad)} undecodable messages, 0 handler errors" in last, last


# ------------------------------------------------------------------ the evaluator, in process
def info_of(sim_id, tasks, n_envs):
    s = sim_info_t()
    s.utime, s.sim_id, s.version, s.scene, s.mode = 0, sim_id, "x", "libero_goal", 0
    s.control_hz, s.substeps, s.timestep_s, s.action_space = 20.0, 25, 0.002, 0
    s.n_tasks, s.task_names, s.task_instructions = len(tasks), [f"t{i}" for i in range(len(tasks))], list(tasks)
    s.n_objects, s.object_names, s.n_fixture_joints, s.fixture_joint_names = 0, [], 0, []
    s.n_cameras, s.camera_names, s.nq, s.nv, s.nu, s.na, s.nmocap = 0, [], 0, 0, 0, 0, 0
    s.n_envs, s.env_status, s.env_episode_id, s.env_step = n_envs, [0] * n_envs, [-1] * n_envs, [0] * n_envs
    s.control_steps_total, s.rejected_messages = 0, 0
    return s


def test_evaluator_keeps_a_sim_despite_forged_heartbeats_and_ignores_foreign_rejections(tmp_path, capsys):
    args = evaluate.Args(out=str(tmp_path), lcm_url="memq://")
    ev = evaluate.Evaluator(args, Bus("memq://"), [(0, 1, 20, 0)], tmp_path, 1)
    real = info_of("lab", TASKS, 2)
    ev.on_info(SIM_INFO, real)
    assert "lab" not in ev.sims                        # adopted on its second identical heartbeat
    ev.on_info(SIM_INFO, real)
    for forged in (info_of("lab", TASKS[::-1], 2), info_of("lab", TASKS, 5), info_of("lab", TASKS[:3], 1)):
        for _ in range(3):
            ev.on_info(SIM_INFO, forged)
    assert ev.sims["lab"]["info"] is real and ev.ignored_infos == 9
    ev.on_info(SIM_INFO, real)
    ev.tick()                                          # starts the rollout on lab/0
    ro = ev.running[("lab", 0)]

    def event(type_, **f):
        e = event_t()
        e.utime, e.sim_id, e.env_id, e.episode_id, e.request_id, e.type = 0, "lab", 0, ro["episode"], -1, type_
        e.step, e.message, e.end_reason, e.instruction, e.success, e.success_step = 5, "", 0, "", False, -1
        e.n_tasks, e.first_success_step = len(TASKS), [-1] * len(TASKS)
        for k, v in f.items():
            setattr(e, k, v)
        return e
    for _ in range(20):   # other senders' bad chunks / instructions for our env, in our episode
        ev.on_event(EVENT, event(event_t.REJECTED_INPUT, message="RESTEER_ACTION: action 0[0] = nan is not finite"))
        ev.on_event(EVENT, event(event_t.REJECTED_INPUT, message="RESTEER_INSTRUCTION: apply_at_step 3 already "
                                 "passed (env at step 5)"))
    ev.on_event(EVENT, event(event_t.EPISODE_END, end_reason=event_t.END_SUCCESS, instruction=TASKS[1],
                             success=True, success_step=999, step=999, first_success_step=[999] * len(TASKS)))
    ev.on_event(EVENT, event(event_t.EPISODE_END, end_reason=event_t.END_SUCCESS, instruction=TASKS[1],
                             success=True, success_step=10, step=30))   # success without a first success
    assert ev.running.get(("lab", 0)) is ro and ev.redone == 0 and ev.attempts == {}
    assert ev.foreign == 40 and ev.ignored_events == 2
    # its own rejections still count: the reset (request id) and the switch at k = 20
    ev.on_event(EVENT, event(event_t.REJECTED_INPUT, message="RESTEER_INSTRUCTION: apply_at_step 20 already passed "
                             "(env at step 25)"))
    assert ev.attempts == {(0, 1, 20, 0): 1} and ("lab", 0) not in ev.running
    ev.tick()
    ro = ev.running[("lab", 0)]
    assert ro["episode"] % 16 == 1                  # a new episode id per start
    ev.on_event(EVENT, event(event_t.REJECTED_INPUT, request_id=ro["episode"], message="RESTEER_SIM_CMD: bad"))
    assert ev.attempts == {(0, 1, 20, 0): 2}
    err = capsys.readouterr().err
    assert err.count("contradicting its earlier ones") == 1, err     # warned once per sim
    assert err.count("rejected another sender's message") == 1 and err.count("impossible EPISODE_END") == 1


# ------------------------------------------------------------------ the evaluator, live
class Hostile(threading.Thread):
    """Another sender on the bus: NaN chunks answering every observation (the sim rejects them in
    our rollouts' episodes), forged heartbeats with the real sim's id, impossible EPISODE_ENDs,
    observations of unknown sims with NaN values, garbage."""

    def __init__(self, url, sim_id):
        super().__init__(daemon=True)
        self.lc, self.sim_id, self.stop, self.n = lcm.LCM(url), sim_id, threading.Event(), 0
        self.lc.subscribe(OBS, self.on_obs).set_queue_capacity(10000)
        self.lc.subscribe(SIM_INFO, self.on_info)
        self.lc.subscribe(EVENT, self.on_event)
        self.info, self.armed, self.forged = None, False, 0

    def on_event(self, ch, data):   # forge heartbeats once the evaluator knows the sim (it started episodes)
        try:
            self.armed = self.armed or event_t.decode(data).type == event_t.EPISODE_START
        except ValueError:
            pass

    def on_info(self, ch, data):
        try:
            m = sim_info_t.decode(data)
        except ValueError:   # our own garbage
            return
        if m.sim_id == self.sim_id and self.info is None and m.version != "forged":
            self.info = m

    def on_obs(self, ch, data):
        try:
            o = observation_t.decode(data)
        except ValueError:   # our own garbage
            return
        if o.sim_id != self.sim_id or o.queued_actions or o.episode_over:
            return
        a = action_chunk_t()
        a.utime, a.sim_id, a.env_id, a.episode_id, a.obs_step = 0, o.sim_id, o.env_id, o.episode_id, o.step
        a.instruction, a.action_space, a.horizon, a.dim, a.n_execute = o.instruction, 0, 5, 7, 5
        a.actions = [[math.nan] * 7] * 5
        self.lc.publish(ACTION, a.encode())
        e = event_t()
        e.utime, e.sim_id, e.env_id, e.episode_id, e.request_id, e.type = 0, o.sim_id, o.env_id, o.episode_id, -1, 2
        e.step, e.message, e.end_reason, e.instruction, e.success, e.success_step = 999, "forged", 2, o.instruction, True, 999
        e.n_tasks, e.first_success_step = o.n_tasks, [999] * o.n_tasks
        self.lc.publish(EVENT, e.encode())
        o.sim_id, o.eef_pos = "ghost", [math.nan] * 3      # an unknown sim, NaN values
        self.lc.publish(OBS, o.encode())
        self.n += 1

    def run(self):
        t_next = 0.0
        while not self.stop.is_set():
            self.lc.handle_timeout(20)
            if self.armed and self.info is not None and time.time() > t_next:
                f = sim_info_t.decode(self.info.encode())
                f.version, f.task_instructions, f.task_names = "forged", f.task_instructions[::-1], f.task_names[::-1]
                f.n_envs, f.env_status, f.env_episode_id, f.env_step = 5, [2] * 5, [7] * 5, [3] * 5
                self.lc.publish(SIM_INFO, f.encode())
                self.forged += 1
                for ch in (SIM_INFO, EVENT, OBS):
                    self.lc.publish(ch, b"\x00garbage")
                t_next = time.time() + 0.25


SMALL = dict(sources="3", targets="3,9", switch_steps="0:100:50", repeats=1, step_limit=200, discover_s=1.0,
             sim_timeout_s=3.0, max_attempts=2)


def test_hostile_senders_change_no_evaluation_result(tmp_path, capsys):
    url = bus_url()
    with sim_daemon(url, "--envs", 2, sim_id="s1"):
        pol = start_policy(url, tmp_path / "policy.stderr")
        try:
            ref = evaluate.Args(out=str(tmp_path / "ref"), lcm_url=url, **SMALL)
            assert evaluate.main(ref) == 0
            capsys.readouterr()
            h = Hostile(url, "s1")
            h.start()
            try:
                hostile = evaluate.Args(out=str(tmp_path / "hostile"), lcm_url=url, **SMALL)
                assert evaluate.main(hostile) == 0
            finally:
                h.stop.set()
                h.join(5)
            assert pol.poll() is None
        finally:
            pol.kill()
            pol.wait()
    err = capsys.readouterr().err
    summary = lambda d: {k: v for k, v in json.loads((tmp_path / d / "summary.json").read_text()).items()  # noqa: E731
                         if k != "config"}
    assert summary("hostile") == summary("ref") and summary("ref")["num_rollouts"] == 4
    recs = lambda d: sorted(json.dumps({k: v for k, v in json.loads(ln).items() if k != "env_id"}, sort_keys=True)  # noqa: E731
                            for ln in (tmp_path / d / "rollouts.jsonl").read_text().splitlines())
    assert recs("hostile") == recs("ref")
    assert h.n > 0 and "redoing rollout" not in err, err
    assert err.count("contradicting its earlier ones") == 1, err
    stats = json.loads((tmp_path / "hostile" / "run_stats.json").read_text())
    assert stats["foreign_rejections"] > 0 and stats["ignored_events"] > 0 and stats["ignored_heartbeats"] > 0
    assert stats["decode_errors"] > 0 and stats["redone_rollouts"] == 0 and h.is_alive() is False and h.forged > 0
    last = [ln for ln in err.splitlines() if ln.startswith("evaluate: ") and "foreign" in ln][-1]
    assert f"{stats['foreign_rejections']} foreign rejections" in last


def test_evaluate_without_a_policy_says_so_and_gives_up(url, tmp_path):
    with sim_daemon(url, "--envs", 2, sim_id="lonely"):
        t0 = time.time()
        p = subprocess.Popen([PY, str(ROOT / "tools" / "evaluate.py"), "--out", str(tmp_path / "ev"), "--lcm-url", url,
                              "--sources", "3", "--targets", "3", "--switch-steps", "0:10:10", "--repeats", "2",
                              "--discover-s", "1", "--stall-timeout-s", "2", "--max-attempts", "2",
                              "--give-up-s", "15"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        said = None
        lines = []
        watchdog = threading.Timer(60, p.kill)
        watchdog.start()
        for line in p.stderr:
            lines.append(line.rstrip("\n"))
            if said is None and line.startswith("waiting: no policy answers observations of sim lonely"):
                said = time.time() - t0
        rc = p.wait(30)
        watchdog.cancel()
    assert said is not None and said < 13, lines
    assert "start one: .venv/bin/python tools/serve_policy.py --checkpoint ckpt/base/policy" in \
        next(ln for ln in lines if ln.startswith("waiting:"))
    assert rc == 1 and lines[-1].startswith("error: no policy answers observations of sim lonely"), lines
    assert sum(ln.startswith("error:") for ln in lines) == 1
    assert not any("redoing rollout" in ln or "failed" in ln for ln in lines), lines   # no attempts burned
    assert time.time() - t0 < 25
