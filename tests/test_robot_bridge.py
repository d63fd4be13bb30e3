"""tools/robot_bridge.py: the safety logic (pure), and the bridge on the bus with the fake robot.

    cd /work/main && unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' \
        sh .venv/bin/python -m pytest -q tests/test_robot_bridge.py
"""
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

import robot_bridge as rb
from simbus import ACTION, Bus, SimClient, now_us
from resteer import action_chunk_t, event_t

BOX = ([0.2, -0.5, 0.1], [0.8, 0.5, 0.8])
Q0 = rb.RESET_JOINTS_RAD


def safety(vmax=1.0, watchdog_s=0.5):
    return rb.Safety(vmax, *BOX, watchdog_s=watchdog_s, tool_offset_m=0.1034)


def act(*v, g=0.0):
    return np.r_[np.asarray(v + (0.0,) * (7 - len(v)), float), g]


def chunk(actions, space=action_chunk_t.JOINT_VELOCITY, n_execute=None, step=0, episode=-1,
          instruction="close the oven"):
    a = action_chunk_t()
    a.utime, a.sim_id, a.env_id, a.episode_id, a.obs_step = now_us(), "droid", 0, episode, step
    a.instruction, a.action_space = instruction, space
    acts = np.asarray(actions, np.float32)
    a.horizon, a.dim = acts.shape
    a.actions, a.n_execute = acts.tolist(), n_execute or a.horizon
    return a


# ---------------------------------------------------------------------------- kinematics
def test_panda_fk_known_poses():
    assert np.allclose(rb.panda_fk(np.zeros(7))[:3, 3], [0.088, 0, 0.926])   # straight up: flange
    T = rb.panda_fk(Q0, 0.1034)                       # DROID's reset pose: gripper pointing down
    assert np.allclose(T[:3, 3], [0.3597, 0, 0.3865], atol=1e-3) and np.allclose(T[:3, 2], [0, 0, -1])
    R = rb.euler_xyz_matrix([0.3, -0.2, 1.1])
    q = rb.quat_wxyz(R)
    w, x, y, z = q
    R2 = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                   [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                   [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    assert np.allclose(R, R2) and np.allclose(R @ R.T, np.eye(3))
    # extrinsic xyz: roll about x first, then pitch about y, then yaw about z
    assert np.allclose(rb.euler_xyz_matrix([0, 0, math.pi / 2]) @ [1, 0, 0], [0, 1, 0])


# ---------------------------------------------------------------------------- safety: speed, workspace
def eef(q):
    return rb.panda_fk(q, 0.1034)[:3, 3]


def test_velocity_limit_scales_the_whole_vector():
    s = safety(vmax=[1.0] * 4 + [0.5] * 3)
    cmd, notes = s.command(act(0.1, 0.2), Q0, eef(Q0), now=0.0)        # 0.3 / 0.6 rad/s: under the limits
    assert np.allclose(cmd, act(0.1, 0.2)) and notes == []
    cmd, notes = s.command(act(1.0, -0.5, 0, 0, 0.1, g=1.0), Q0, eef(Q0), now=0.1)   # joint 1 at 3 rad/s
    assert [k for k, _ in notes] == ["clip"] and "joint 1" in notes[0][1]
    assert np.allclose(cmd[:7], np.r_[1.0, -0.5, 0, 0, 0.1, 0, 0] / 3)   # direction kept, 1 rad/s
    assert cmd[7] == 1.0
    cmd, notes = s.command(act(0, 0, 0, 0, 0, 0.5), Q0, eef(Q0), now=0.2)      # joint 6 at 1.5 > 0.5 rad/s
    assert np.isclose(cmd[5] * 0.2 * 15, 0.5) and "joint 6" in notes[0][1]


def test_gripper_binarized_and_kept_while_holding():
    s = safety()
    assert s.command(act(g=0.7), Q0, eef(Q0), 0.0)[0][7] == 1.0
    assert s.command(act(g=0.3), Q0, eef(Q0), 0.1)[0][7] == 0.0
    assert s.command(act(g=0.7), Q0, eef(Q0), 0.2)[0][7] == 1.0
    hold, _ = s.command(None, Q0, eef(Q0), 0.3)
    assert np.array_equal(hold, act(g=1.0))
    raw = rb.Safety(1.0, *BOX, 0.5, 0.1034, binarize_gripper=False)
    assert raw.command(act(g=0.7), Q0, eef(Q0), 0.0)[0][7] == pytest.approx(0.7)
    assert raw.command(act(g=-0.4), Q0, eef(Q0), 0.0)[0][7] == 0.0      # clipped to [0, 1]


def test_workspace_refuses_outward_motion_only():
    s = safety()
    # joint 2 (shoulder) forward lowers the gripper: find a pose just above z_min = 0.1 m
    q = Q0.copy()
    for _ in range(400):
        if eef(q)[2] < 0.11:
            break
        q[1] += 0.005
    assert 0.1 < eef(q)[2] < 0.11
    out = act(0, 0.3)                               # further down: the predicted pose leaves the box
    assert eef(q + out[:7] * 0.2)[2] < 0.1
    cmd, notes = s.command(out, q, eef(q), 0.0)
    assert [k for k, _ in notes] == ["workspace"] and np.array_equal(cmd[:7], np.zeros(7))
    back = act(0, -0.3)                              # back up: allowed
    cmd, notes = s.command(back, q, eef(q), 0.1)
    assert notes == [] and np.allclose(cmd, back)
    # already outside (measured): moving back toward the box is allowed, further out is not
    q_out = q + out[:7] * 0.2
    assert s.command(back, q_out, eef(q_out), 0.2)[1] == []
    assert s.command(out, q_out, eef(q_out), 0.3)[1][0][0] == "workspace"
    # the check uses the measured pose plus the FK displacement: an offset base frame shifts the box
    assert s.command(act(0.1), Q0, eef(Q0) + [0, 0, 10], 0.4)[1][0][0] == "workspace"


def test_joint_limits_refuse_motion_further_past_the_limit():
    s = safety()
    q = Q0.copy()
    q[5] = rb.PANDA_Q_MIN_RAD[5] + 0.06               # joint 6 near its lower limit (-0.0175 rad)
    cmd, notes = s.command(act(0, 0, 0, 0, 0, -0.1), q, eef(q), 0.0)
    assert notes[0][0] == "joint_limit" and not cmd[:7].any()
    assert s.command(act(0, 0, 0, 0, 0, 0.1), q, eef(q), 0.1)[1] == []


# ---------------------------------------------------------------------------- safety: bad chunks
def test_bad_chunks_are_refused():
    ok = np.zeros((15, 8))
    assert rb.Safety.check_chunk(chunk(ok, n_execute=8)) is None
    nan, inf, big = ok.copy(), ok.copy(), ok.copy()
    nan[3, 2], inf[14, 7], big[0, 0] = np.nan, np.inf, 1.5
    assert "nan is not finite" in rb.Safety.check_chunk(chunk(nan))
    assert "action 14[7] = inf" in rb.Safety.check_chunk(chunk(inf))
    assert "outside [-1, 1]" in rb.Safety.check_chunk(chunk(big))
    assert "horizon x 8, got 10 x 7" in rb.Safety.check_chunk(chunk(np.zeros((10, 7))))
    assert "not JOINT_VELOCITY" in rb.Safety.check_chunk(chunk(ok, space=action_chunk_t.EEF_DELTA))
    assert "n_execute 0" in rb.Safety.check_chunk(_n_execute(chunk(ok), 0))
    assert "n_execute 16" in rb.Safety.check_chunk(_n_execute(chunk(ok), 16))
    c = chunk(ok)
    c.horizon = 14                                   # header and rows disagree
    assert "horizon x 8" in rb.Safety.check_chunk(c)


def _n_execute(c, n):
    c.n_execute = n
    return c


# ---------------------------------------------------------------------------- safety: watchdog
def test_watchdog_holds_reports_once_and_resumes():
    s = safety(watchdog_s=0.5)
    s.reset(now=10.0, gripper=0.0)
    cmd, notes = s.command(act(0.2, g=1.0), Q0, eef(Q0), 10.1)
    assert notes == [] and cmd[0] == pytest.approx(0.2)
    for t in (10.2, 10.4, 10.59):                    # waiting, under the timeout: held, no report
        cmd, notes = s.command(None, Q0, eef(Q0), t)
        assert notes == [] and np.array_equal(cmd, act(g=1.0))
    cmd, notes = s.command(None, Q0, eef(Q0), 10.61)
    assert [k for k, _ in notes] == ["stall"] and np.array_equal(cmd, act(g=1.0)) and s.stalled
    assert s.command(None, Q0, eef(Q0), 11.5)[1] == []        # once per stall
    cmd, notes = s.command(act(-0.1), Q0, eef(Q0), 12.0)      # actions again: they move the arm
    assert [k for k, _ in notes] == ["resume"] and cmd[0] == pytest.approx(-0.1) and not s.stalled
    assert s.command(None, Q0, eef(Q0), 12.3)[1] == []
    assert s.command(None, Q0, eef(Q0), 12.6)[1][0][0] == "stall"   # a second stall is reported again
    s.reset(now=20.0, gripper=0.0)                             # a new episode counts from its start
    assert s.command(None, Q0, eef(Q0), 20.4)[1] == [] and s.command(None, Q0, eef(Q0), 20.5)[1][0][0] == "stall"


def test_droid_backend_without_droid_is_a_clear_error():
    env = dict(os.environ, PYTHONPATH=f"{ROOT}:{ROOT / 'tools'}:{ROOT / 'build' / 'lcmgen' / 'python'}")
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "robot_bridge.py"), "--backend", "droid",
                        "--lcm-url", "memq://"], env=env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and r.stderr.strip().splitlines()[-1].startswith(
        "error: the droid package is not installed")
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "robot_bridge.py"), "--workspace-m", "1,2,3",
                        "--lcm-url", "memq://"], env=env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and r.stderr.strip() == "error: --workspace-m: want 6 comma-separated numbers, got '1,2,3'"


# ---------------------------------------------------------------------------- on the bus (netns)
@contextmanager
def bridge(url, *extra):
    env = dict(os.environ, PYTHONPATH=f"{ROOT}:{ROOT / 'tools'}:{ROOT / 'build' / 'lcmgen' / 'python'}")
    err = tempfile.NamedTemporaryFile("w", suffix=".stderr", delete=False)
    proc = subprocess.Popen([sys.executable, str(ROOT / "tools" / "robot_bridge.py"), "--backend", "fake",
                             "--lcm-url", url, "--run-s", "60", *map(str, extra)], env=env, stderr=err,
                            stdout=subprocess.DEVNULL)
    try:
        yield proc, lambda: Path(err.name).read_text()
    finally:
        proc.kill()
        proc.wait()
        err.close()
        os.unlink(err.name)


def at_step(c, step, timeout_s=10.0):
    return c.wait(lambda: (n := c.obs.get(0)) is not None and n.step == step and n, f"step {step}", timeout_s)


def test_bridge_moves_on_chunks_refuses_nan_and_stalls(url):
    with bridge(url, "--instruction", "close the oven", "--watchdog-s", 0.4, "--republish-s", 0.3) as (proc, err):
        c = SimClient(Bus(url), "droid")
        assert c.wait_info().action_space == action_chunk_t.JOINT_VELOCITY and c.info.control_hz == 15
        o = at_step(c, 0)
        assert o.queued_actions == 0 and o.instruction == "close the oven" and o.task_index == 0
        ep = o.episode_id
        assert abs(ep - time.time()) < 60                   # episode ids are unique per start
        assert np.allclose(o.joint_pos, Q0) and np.allclose(o.eef_pos, eef(Q0))
        a = np.zeros((15, 8))
        a[:, 0], a[:, 2], a[:, 7] = 0.3, -0.1, 0.9        # 0.9 and 0.3 rad/s: under the 1 rad/s limit
        t0 = time.monotonic()
        c.bus.publish(ACTION, chunk(a, n_execute=8, episode=ep))
        o8 = c.wait(lambda: (n := c.obs.get(0)) is not None and n.step == 8 and n, "step 8")
        assert time.monotonic() - t0 >= 7 / 15            # 15 Hz
        assert o8.queued_actions == 0
        dq = np.asarray(o8.joint_pos) - o.joint_pos
        assert np.allclose(dq, [8 * 0.3 * 0.2, 0, -8 * 0.1 * 0.2, 0, 0, 0, 0], atol=1e-5)
        assert o8.gripper_command == 1.0 and o8.gripper_opening_m == 0.0
        assert np.allclose(o8.last_action, np.float32([0.3, 0, -0.1, 0, 0, 0, 0]))
        # a NaN chunk: one REJECTED_INPUT, one stderr line, no motion (republished observations stay put)
        bad = a.copy()
        bad[2, 3] = np.nan
        c.bus.publish(ACTION, chunk(bad, step=8, episode=ep))
        c.wait(lambda: any(e.type == event_t.REJECTED_INPUT for e in c.events), "the rejection", 3)
        c.wait(lambda: any(e.type == event_t.STALL for e in c.events), "the stall", 3)
        time.sleep(0.5)
        while c.bus.handle(0.01):
            pass
        assert c.obs[0].step == 8 and np.allclose(c.obs[0].joint_pos, o8.joint_pos)
        assert [e.type for e in c.events].count(event_t.STALL) == 1
        assert [line for line in err().splitlines() if "rejected" in line] == [
            "droid: rejected RESTEER_ACTION: action 2[3] = nan is not finite or outside [-1, 1]"]
        # a late chunk (old step) is dropped quietly; a good one for step 8 moves the arm again
        c.bus.publish(ACTION, chunk(a, step=0, n_execute=2, episode=ep))
        c.bus.publish(ACTION, chunk(-a, step=8, n_execute=2, episode=ep))
        o10 = at_step(c, 10)
        assert np.allclose(np.asarray(o10.joint_pos) - o8.joint_pos, [-0.12, 0, 0.04, 0, 0, 0, 0], atol=1e-5)
        assert "actions again after" in err()
        # switch now: INSTRUCTION_APPLIED, the step re-published under the new instruction
        c.instruct("put the white bowl in the sink")
        c.wait(lambda: c.obs[0].instruction == "put the white bowl in the sink", "the switch", 3)
        assert c.obs[0].step == 10 and c.obs[0].instruction_step == 10 and c.obs[0].task_index == 3
        assert any(e.type == event_t.INSTRUCTION_APPLIED for e in c.events)
        n_rej = sum(e.type == event_t.REJECTED_INPUT for e in c.events)
        c.instruct("do a backflip")
        c.wait(lambda: sum(e.type == event_t.REJECTED_INPUT for e in c.events) > n_rej, "unknown rejected", 3)
        assert "unknown instruction 'do a backflip' (known: close the oven;" in c.events[-1].message
        # a chunk under the old instruction is stale now
        c.bus.publish(ACTION, chunk(a, step=10, episode=ep))
        time.sleep(0.4)
        while c.bus.handle(0.01):
            pass
        assert c.obs[0].step == 10 and proc.poll() is None


def test_reset_command_and_step_limit(url):
    with bridge(url) as (proc, err):
        c = SimClient.discover(Bus(url))
        assert c.sim_id == "droid" and list(c.info.env_status) == [0]       # idle until a RESET
        o = c.reset(0, seed=5, instruction="close the oven", step_limit=3)
        assert o.step == 0 and o.episode_id == 5 and o.layout_seed == -1
        c.bus.publish(ACTION, chunk(np.full((4, 8), 0.1), episode=5, n_execute=4))
        c.wait(lambda: any(e.type == event_t.EPISODE_END for e in c.events), "the episode end", 5)
        assert c.obs[0].step == 3 and c.obs[0].episode_over
        end = [e for e in c.events if e.type == event_t.EPISODE_END][0]
        assert end.end_reason == event_t.END_STEP_LIMIT and end.episode_id == 5
        with pytest.raises(Exception, match="unknown instruction"):
            c.reset(0, seed=6, instruction="fly")


def test_policy_process_openpi_droid_map_drives_the_bridge(url):
    """The deploy path of docs/deploy.md: bridge (fake) + serve_policy --backend openpi --openpi-map droid
    (the built-in DROID map, = docs/openpi_droid_map.json): its open-loop horizon 8 is the default n_execute."""
    from test_openpi import DROID_KEYS, DROID_MAP, FakeOpenpi, policy
    assert json.loads((ROOT / "docs" / "openpi_droid_map.json").read_text()) == DROID_MAP
    with FakeOpenpi() as srv, bridge(url, "--instruction", "close the oven", "--cameras", "exterior_1_left=1,wrist=2"), \
            policy(url, srv.port, "--openpi-map", "droid") as pol:
        c = SimClient(Bus(url), "droid")
        # the policy answers within milliseconds, so step 0 may be gone before this client looks:
        # wait for a step >= 8 and compare with the reset pose
        o8 = c.wait(lambda: (n := c.obs.get(0)) is not None and n.step >= 8 and n, "step 8")
        req = srv.requests[0]
        assert set(req) == DROID_KEYS and req["prompt"] == "close the oven"
        for k in ("observation/exterior_image_1_left", "observation/wrist_image_left"):
            assert req[k].shape == (224, 224, 3) and req[k].dtype == np.uint8
        assert np.allclose(req["observation/joint_position"], Q0, atol=1e-6)
        assert np.allclose(req["observation/gripper_position"], [0.0])                   # open
        # the stand-in server answers actions[0][0] = len(prompt) / 100, zeros elsewhere (15 x 8):
        # after s steps, the first actions of chunks 0, 8, ... < s have moved joint 0
        moved = (o8.step - 1) // 8 + 1
        assert np.allclose(np.asarray(o8.joint_pos) - Q0, [moved * 0.14 * 0.2, 0, 0, 0, 0, 0, 0], atol=1e-5)
        c.wait(lambda: c.obs[0].step >= 16, "step 16")                                # replanned every 8 steps (open-loop horizon 8)
        assert len(srv.requests) >= 2 and {r["prompt"] for r in srv.requests} == {"close the oven"}
        assert pol.errors() == []
