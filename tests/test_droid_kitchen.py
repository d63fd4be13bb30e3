"""The droid_kitchen scene (DROID conventions) through the real daemon: sim info, the reset joints,
joint-velocity tracking (0.2 rad x action per step), the absolute gripper position, rejected bad
actions, no predicate true after reset, determinism across thread counts, and each of the 4 tasks
made true through the JOINT_VELOCITY action interface only, by Jacobian-based (resolved-rate)
waypoint scripts on the measured joints (Panda kinematics from tools/panda.py).

    unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' sh \
        .venv/bin/python -m pytest -q tests/test_droid_kitchen.py
"""
import io
import math
import subprocess

import numpy as np
import pytest
from conftest import SIM, bus_url, client, sim_daemon
from PIL import Image

from resteer import action_chunk_t, event_t, image_t
from panda import RESET_JOINTS_RAD, panda_fk
from simbus import ACTION, now_us

SCENE = ("--scene", "droid_kitchen")
TASKS = ["close the oven", "put the tea bag in the drawer", "put the white bowl in the sink",
         "put the white bowl on the shelf"]

# ---------------------------------------------------------------- a resolved-rate waypoint driver
BASE_M = np.array([-0.55, 0.0, 0.92])   # robot base in the world (sim/scenes/droid_kitchen.xml)
TOOL_M = 0.1034                          # eef site along the flange z axis
DOWN = np.diag([1.0, -1.0, -1.0])        # hand pointing down, hand x = world x (yaw 0)


def rot_err(R, Rd):
    return 0.5 * sum(np.cross(R[:, i], Rd[:, i]) for i in range(3))


def rz(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


HAND_YAW = rz(-math.pi / 4)              # the hand is mounted -45 deg about the flange z (as on a Panda)


def jacobian(q):
    T0 = panda_fk(q, TOOL_M)
    T0[:3, :3] = T0[:3, :3] @ HAND_YAW
    J = np.zeros((6, 7))
    h = 1e-6
    for i in range(7):
        dq = q.copy(); dq[i] += h
        T = panda_fk(dq, TOOL_M)
        T[:3, :3] = T[:3, :3] @ HAND_YAW
        J[:3, i] = (T[:3, 3] - T0[:3, 3]) / h
        J[3:, i] = rot_err(T0[:3, :3], T[:3, :3]) / h
    return T0, J


def ik_action(o, target, yaw, grip, vmax_m=0.02):
    """One joint-velocity action (8 values) moving the eef toward target (world, m) pointing down at yaw."""
    q = np.array(o.joint_pos)
    T, J = jacobian(q)
    ep = target - (BASE_M + T[:3, 3])
    n = np.linalg.norm(ep)
    if n > vmax_m:
        ep *= vmax_m / n
    er = rot_err(T[:3, :3], rz(yaw) @ DOWN)
    n = np.linalg.norm(er)
    if n > 0.15:
        er *= 0.15 / n
    e = np.r_[ep, er]
    JJt = J @ J.T + 1e-4 * np.eye(6)
    Jp = J.T @ np.linalg.inv(JJt)
    dq = Jp @ e + (np.eye(7) - Jp @ J) @ (0.2 * (RESET_JOINTS_RAD - q))
    a = dq / 0.2
    m = np.abs(a).max()
    if m > 1:
        a /= m
    return np.r_[a, grip]


def eef(o):
    return np.array(o.eef_pos)


def reach(sim, o, target, yaw, grip, tol_m=0.005, max_steps=80, vmax_m=0.02):
    target = np.asarray(target, float)
    for _ in range(max_steps):
        if np.linalg.norm(eef(o) - target) < tol_m or o.episode_over:
            break
        o = sim.act(o, [ik_action(o, target, yaw, grip, vmax_m)], 1)
    return o


def hold(sim, o, yaw, grip, steps):
    target = eef(o)
    for _ in range(steps):
        o = sim.act(o, [ik_action(o, target, yaw, grip)], 1)
    return o


def named(o, names, values, key):
    return np.array(values[list(names).index(key)])


def obj(o, name):
    return named(o, o.object_names, o.object_pose, name)


def fixture(o, name):
    return named(o, o.fixture_names, o.fixture_pose, name)[:3]


def fjoint(o, name):
    return float(named(o, o.fixture_joint_names, o.fixture_joint_pos, name))


def close_oven(sim, o):
    """Push the door's top edge closed with the closed fingertips, the hand above the door."""
    h = fixture(o, "oven")[:2] + np.array([-0.125, -0.1])     # hinge axis (xy)
    theta = fjoint(o, "oven_door_joint")
    r, z = 0.12, 1.085
    dirn = lambda phi: np.array([-math.sin(phi), math.cos(phi)])
    out = lambda phi: np.array([-math.cos(phi), -math.sin(phi)])   # the door's outer normal
    p = lambda phi, c: np.r_[h + r * dirn(phi) + c * out(phi), z]
    phi0 = theta + 0.3
    o = reach(sim, o, p(phi0, 0.04) + [0, 0, 0.12], phi0, 1.0, tol_m=0.01)
    o = reach(sim, o, p(phi0, 0.04), phi0, 1.0)
    for phi in np.linspace(phi0, -0.08, 30):
        o = reach(sim, o, p(phi, 0.01), max(phi, 0.0), 1.0, max_steps=2)
    o = reach(sim, o, eef(o) + [-0.08, -0.04, 0.05], 0, 1.0, tol_m=0.01)
    return o


def pick_bowl(sim, o):
    b = obj(o, "white_bowl")[:3]
    g = b + [-0.046, 0, 0.037]
    o = reach(sim, o, g + [0, 0, 0.12], math.pi / 2, 0.0, tol_m=0.01)
    o = reach(sim, o, g, math.pi / 2, 0.0, max_steps=60)
    o = hold(sim, o, math.pi / 2, 1.0, 6)
    o = reach(sim, o, eef(o) + [0, 0, 0.22], math.pi / 2, 1.0, tol_m=0.01)
    return o


def place_bowl(sim, o, centre, z_release):
    """Carry the held bowl so its centre is over centre (xy), lower to z_release (eef), open, retreat."""
    off = eef(o)[:2] - obj(o, "white_bowl")[:2]
    tgt = np.r_[np.asarray(centre)[:2] + off, eef(o)[2]]
    o = reach(sim, o, tgt, math.pi / 2, 1.0, tol_m=0.01, max_steps=100)
    o = reach(sim, o, np.r_[tgt[:2], z_release], math.pi / 2, 1.0, tol_m=0.006)
    o = hold(sim, o, math.pi / 2, 0.0, 8)
    o = reach(sim, o, eef(o) + [-0.05, 0, 0.1], math.pi / 2, 0.0, tol_m=0.01)
    return hold(sim, o, math.pi / 2, 0.0, 10)


def bowl_in_sink(sim, o):
    o = pick_bowl(sim, o)
    s = fixture(o, "sink")
    return place_bowl(sim, o, s, 0.9 + 0.01 + 0.037 + 0.015)


def bowl_on_shelf(sim, o):
    o = pick_bowl(sim, o)
    u = fixture(o, "drawer_unit")
    return place_bowl(sim, o, u, 0.9 + 0.14 + 0.037 + 0.015)


def tea_bag_in_drawer(sim, o):
    u = fixture(o, "drawer_unit")
    bar = u + [-0.16, 0, 0.07]
    hook = bar + [0.026, 0, 0]
    o = reach(sim, o, hook + [0, 0, 0.12], 0, 1.0, tol_m=0.01)
    o = reach(sim, o, hook, 0, 1.0)
    o = reach(sim, o, hook + [-0.14, 0, 0], 0, 1.0, vmax_m=0.012, max_steps=60)
    o = reach(sim, o, eef(o) + [0, 0, 0.1], 0, 1.0, tol_m=0.01)
    q = fjoint(o, "drawer_joint")
    t = obj(o, "tea_bag")[:3]
    g = t + [0, 0, 0.03]
    o = reach(sim, o, g + [0, 0, 0.1], 0, 0.0, tol_m=0.01)
    o = reach(sim, o, g, 0, 0.0)
    o = hold(sim, o, 0, 1.0, 6)
    o = reach(sim, o, eef(o) + [0, 0, 0.1], 0, 1.0, tol_m=0.01)
    q = fjoint(o, "drawer_joint")
    drop = np.r_[u[0] - q - 0.05, u[1], 1.10]
    o = reach(sim, o, eef(o) + [0, 0, 0.07], 0, 1.0, tol_m=0.01)
    o = reach(sim, o, drop, 0, 1.0, tol_m=0.008)
    o = reach(sim, o, drop - [0, 0, 0.12], 0, 1.0, tol_m=0.006)
    o = hold(sim, o, 0, 0.0, 8)
    o = reach(sim, o, eef(o) + [0, 0, 0.08], 0, 0.0, tol_m=0.01)
    q = fjoint(o, "drawer_joint")
    push = np.r_[u[0] - 0.16 - q - 0.035, u[1], 0.97]
    o = reach(sim, o, push + [0, 0, 0.1], 0, 1.0, tol_m=0.01)
    o = reach(sim, o, push, 0, 1.0)
    o = reach(sim, o, push + [q + 0.02, 0, 0], 0, 1.0, vmax_m=0.012, max_steps=60)
    o = reach(sim, o, eef(o) + [-0.05, 0, 0.08], 0, 0.0, tol_m=0.01)
    return hold(sim, o, 0, 0.0, 5)


# ---------------------------------------------------------------- tests
def chunk(o, actions, **over):
    a = action_chunk_t()
    a.utime, a.sim_id, a.env_id, a.episode_id, a.obs_step = now_us(), o.sim_id, o.env_id, o.episode_id, o.step
    a.instruction, a.action_space = o.instruction, action_chunk_t.JOINT_VELOCITY
    a.actions = [list(map(float, r)) for r in actions]
    a.horizon, a.dim, a.n_execute = len(actions), len(actions[0]), len(actions)
    for k, v in over.items():
        setattr(a, k, v)
    return a


def test_sim_info_reports_droid_conventions(url):
    with sim_daemon(url, *SCENE):
        info = client(url).info
    assert info.scene == "droid_kitchen"
    assert info.control_hz == 15.0 and info.substeps == 30
    assert abs(info.substeps * info.timestep_s - 1 / 15) < 1e-15
    assert info.action_space == action_chunk_t.JOINT_VELOCITY   # 8 values per action
    assert list(info.task_instructions) == TASKS
    assert list(info.task_names) == ["_".join(t.split()) for t in TASKS]   # as tools/robot_bridge.py names them
    assert list(info.object_names) == ["tea_bag", "white_bowl"]
    assert list(info.fixture_joint_names) == ["drawer_joint", "oven_door_joint"]
    assert {"exterior_1_left", "exterior_2_left", "wrist"} <= set(info.camera_names)


def test_reset_pose_joint_velocity_tracking_and_gripper(url):
    with sim_daemon(url, *SCENE):
        sim = client(url)
        o = sim.reset(0, seed=3, instruction=TASKS[0])
        q0 = np.array(o.joint_pos)
        assert np.abs(q0 - RESET_JOINTS_RAD).max() < 1e-3, q0
        assert np.allclose(o.eef_pos, BASE_M + panda_fk(q0, TOOL_M)[:3, 3], atol=1e-4)   # Panda kinematics
        assert o.gripper_opening_m > 0.075 and o.gripper_command == -1.0
        v = 0.25 * np.array([1, -1, 1, 1, 1, -1, 1])
        qs = [q0]
        for _ in range(8):
            o = sim.act(o, [np.r_[v, 0.0]], 1)
            qs.append(np.array(o.joint_pos))
            assert np.allclose(o.last_action, v, atol=1e-6)       # the 7 joint velocities, as the robot bridge
        per_step = np.diff(qs, axis=0) / 0.2                        # in action units
        assert np.abs(per_step[0] - v).max() < 0.03, per_step[0]     # from rest: within 12 %
        assert np.abs(per_step[1:] - v).max() < 0.02, per_step       # moving: within 8 %
        assert np.abs((qs[-1] - q0) / (0.2 * 8) - v).max() < 0.015
        for _ in range(6):
            o = sim.act(o, [np.r_[np.zeros(7), 1.0]], 1)              # absolute gripper position: closed
        assert o.gripper_opening_m < 0.003 and o.gripper_command == 1.0
        for _ in range(6):
            o = sim.act(o, [np.r_[np.zeros(7), 0.5]], 1)              # half way
        assert 0.03 < o.gripper_opening_m < 0.05 and o.gripper_command == 0.0


def test_bad_actions_rejected_one_line_each_daemon_keeps_running(url):
    with sim_daemon(url, *SCENE) as d:
        sim = client(url)
        o = sim.reset(0, seed=1, instruction=TASKS[2])
        good = [[0.1] * 7 + [0.0]] * 2
        bad = {"nan": chunk(o, [[float("nan")] * 8]),
               "range": chunk(o, [[0.0] * 6 + [1.5, 0.0]]),
               "gripper range": chunk(o, [[0.0] * 7 + [-1.2]]),
               "dim": chunk(o, [[0.0] * 7]),
               "space": chunk(o, good, action_space=action_chunk_t.EEF_DELTA)}
        for c in bad.values():
            sim.bus.publish(ACTION, c)
        rejected = lambda: [e for e in sim.events if e.type == event_t.REJECTED_INPUT]
        sim.wait(lambda: len(rejected()) == len(bad), "one rejection per bad chunk")
        msgs = [e.message for e in rejected()]
        assert "not finite" in msgs[0] and "outside [-1, 1]" in msgs[1] and "outside [-1, 1]" in msgs[2]
        assert "horizon x 8" in msgs[3] and "JOINT_VELOCITY" in msgs[4]
        lines = [ln for ln in d.stderr_lines() if "rejected" in ln]
        assert len(lines) == len(bad) and all("\n" not in ln for ln in lines)
        assert d.proc.poll() is None
        o2 = sim.act(o, good)                                         # nothing changed; a good chunk still runs
        assert o2.step == o.step + 2 and o.queued_actions == 0


def test_libero_goal_rejects_joint_velocity_chunks(url):
    with sim_daemon(url):
        sim = client(url)
        o = sim.reset(0, seed=1, instruction="put the bowl on the plate")
        sim.bus.publish(ACTION, chunk(o, [[0.0] * 8]))
        sim.wait(lambda: any(e.type == event_t.REJECTED_INPUT for e in sim.events), "rejection")
        assert "is not EEF_DELTA" in [e for e in sim.events if e.type == event_t.REJECTED_INPUT][0].message


def test_no_predicate_true_after_reset_for_30_seeds(url):
    with sim_daemon(url, *SCENE, "--envs", 2, "--threads", 2):
        sim = client(url)
        doors = set()
        for seed in range(30):
            o = sim.reset(seed % 2, seed=seed, instruction=TASKS[seed % 4])
            assert not any(o.task_success), (seed, list(o.task_success))
            assert all(s == -1 for s in o.first_success_step)
            doors.add(round(fjoint(o, "oven_door_joint"), 3))
            assert 0.95 < fjoint(o, "oven_door_joint") < 1.4 and abs(fjoint(o, "drawer_joint")) < 1e-3
    assert len(doors) > 25                                            # the door angle is part of the layout


def _trace(threads):
    url = bus_url()
    with sim_daemon(url, *SCENE, "--envs", 2, "--threads", threads):
        sim = client(url)
        other = sim.reset(1, seed=8, instruction=TASKS[1], step_limit=100)
        sim.send_chunk(other, np.zeros((10, 8)), 10)                  # a busy neighbour
        o = sim.reset(0, seed=7, instruction=TASKS[3], step_limit=100)
        rng, out = np.random.default_rng(0), []
        while o.step < 20:
            a = np.c_[np.clip(rng.normal(0, 0.3, (5, 7)), -1, 1), np.full(5, float(o.step >= 10))]
            o = sim.act(o, a)
            out.append((o.step, tuple(o.joint_pos), tuple(map(tuple, o.object_pose)), tuple(o.state.qpos),
                        tuple(o.state.qvel), tuple(o.state.ctrl), tuple(o.fixture_joint_pos)))
        same_layout = sim.reset(0, seed=7, instruction=TASKS[3], episode_id=99)
        return out, same_layout


def test_same_seed_bitwise_identical_across_1_and_2_threads():
    (a, first_a), (b, first_b) = _trace(1), _trace(2)
    assert a == b and len(a) == 4
    assert first_a.state.qpos == first_b.state.qpos


@pytest.mark.parametrize("k, script", [(0, close_oven), (1, tea_bag_in_drawer), (2, bowl_in_sink),
                                       (3, bowl_on_shelf)], ids=["oven", "drawer", "sink", "shelf"])
def test_task_predicate_made_true_through_joint_velocity_actions(url, k, script):
    with sim_daemon(url, *SCENE) as d:
        sim = client(url)
        for seed in (1, 2):
            o = sim.reset(0, seed=seed, instruction=TASKS[k], step_limit=400)
            assert not o.task_success[k]
            o = script(sim, o)
            assert o.task_success[k] and 0 < o.first_success_step[k] <= o.step, (seed, list(o.task_success))
            others = [o.task_success[j] for j in range(4) if j != k and not (k >= 2 and j >= 2)]
            assert not any(others), (seed, list(o.task_success))
        assert d.proc.poll() is None


def test_three_droid_cameras_render_and_camera_rate_is_bounded(url):
    cams = ["exterior_1_left", "exterior_2_left", "wrist"]
    with sim_daemon(url, *SCENE, "--cameras", ",".join(cams), "--camera-hz", 15, "--camera-size", 64):
        sim = client(url)
        frames = {}
        for c in cams:
            sim.bus.subscribe("RESTEER_IMAGE_" + c.upper(), image_t,
                              lambda ch, m: frames.setdefault((m.camera, m.step), m))
        o = sim.reset(0, seed=2, instruction=TASKS[0])
        o = sim.act(o, [[0.3] * 7 + [0.0]])
        sim.wait(lambda: all((c, s) in frames for c in cams for s in (0, 1)), "frames of steps 0 and 1")
    imgs = {c: np.asarray(Image.open(io.BytesIO(bytes(frames[(c, 1)].data))).convert("RGB")) for c in cams}
    for c, im in imgs.items():
        assert im.shape == (64, 64, 3) and im.std() > 10, c            # a real picture, not a blank frame
    assert np.abs(imgs["exterior_1_left"].astype(int) - imgs["exterior_2_left"]).mean() > 10   # two different views
    moved = np.asarray(Image.open(io.BytesIO(bytes(frames[("wrist", 0)].data))).convert("RGB")).astype(int)
    assert np.abs(moved - imgs["wrist"]).mean() > 1                     # the wrist camera moves with the arm
    r = subprocess.run([str(SIM), *SCENE, "--lcm-url", "memq://", "--camera-hz", "20", "--cameras", "wrist"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode != 0 and r.stderr.strip().startswith("error: --camera-hz must be <= the control rate")
