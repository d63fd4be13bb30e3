"""Scripted closed-loop experts for the droid_kitchen scene (sim/scenes/droid_kitchen.xml, DROID conventions).

    build/resteer-sim --scene droid_kitchen & .venv/bin/python tools/expert.py &   # the expert uses these
    .venv/bin/python tools/inject.py --schedule docs/droid_chain.json --env 0      # the chained sequence

    state = {}                            # or {"rng": np.random.default_rng(seed)} for varied demos
    a = action(task_name, obs, state)     # np.ndarray(8): 7 joint velocities in [-1, 1] (x 0.2 rad/step) + gripper 0..1

obs: simbus.obs_dict(observation) (needs joint_pos, eef_pos, objects, fixtures, joints). Each control step
(15 Hz) the driver turns a Cartesian waypoint into joint velocities by resolved rate on the measured joints:
dq = J+ e + (I - J+ J) 0.2 (q_reset - q), e = the eef position error (clipped to the phase's speed, m per
step) and the orientation error to "hand pointing down at yaw" (clipped to 0.15 rad per step), J the Panda
Jacobian (tools/panda.py), J+ damped. Same state-dict contract as tools/waypoints.py: the caller owns one
dict per episode; state["done"] turns True once the script (incl. its retreat) is over, the caller then
holds (zero joint velocity, gripper as left). Every script starts by rising to a safe height and travelling
above the scene, so it also runs from wherever another task left the arm (a switch restarts it).

Strategies: the oven door is pushed shut by the closed fingertips sweeping round the hinge a little ahead
of the measured door angle; the yellow drawer is pulled by hooking the closed fingers behind its handle bar
and pushed shut with the fingertips; the tea bag is pinched top-down (gripper yaw 0); the white bowl is
held by its -x wall (yaw 90 deg) and carried closed-loop on its measured position.

Randomization (state["rng"], seeded per episode by the caller; knobs drawn once at build time in a fixed
order, then per-step noise from the same rng): grasp / hook / push offsets (+-4 .. +-10 mm), approach
heights 9-15 cm, place points (+-1 .. +-2 cm), per-phase speed x U(0.7, 1.3) (contact phases
x U(0.85, 1.15)), pause lengths x U(0.7, 1.4), Cartesian action noise 1.5 mm / 0.01 rad per step
(halved in contact phases), never on the gripper. Without "rng" every knob is nominal (deterministic).

Success through the daemon: bench/expert_success.py --scene droid_kitchen (docs/performance.md).
"""
from __future__ import annotations

import math

import numpy as np

from panda import RESET_JOINTS_RAD, panda_jacobian
from waypoints import Knobs, anchored, down, obj

TASKS = {
    "close_the_oven": "close the oven",
    "put_the_tea_bag_in_the_drawer": "put the tea bag in the drawer",
    "put_the_white_bowl_in_the_sink": "put the white bowl in the sink",
    "put_the_white_bowl_on_the_shelf": "put the white bowl on the shelf",
}

# ---------------------------------------------------------------- robot and scene geometry (must match the XML)
BASE_M = np.array([-0.55, 0.0, 0.92])     # robot base in the world, identity rotation
TOOL_M = 0.1034                            # eef site along the flange z axis
HAND_YAW_RAD = -math.pi / 4                # the hand is mounted -45 deg about the flange z
JOINT_DELTA_PER_STEP_RAD = 0.2             # action 1.0 = 0.2 rad per step
ROT_STEP_MAX_RAD = 0.15                    # orientation correction per step
NULL_GAIN = 0.2                            # pull toward the reset joints in the Jacobian's null space
SAFE_Z_M = 1.13                            # eef height for travelling above the fixtures (shelf top 1.04)
OPEN, CLOSE = 0.0, 1.0
HINGE_OFF_M = np.array([-0.125, -0.1])     # oven body -> door hinge axis (xy)
DOOR_R_M, DOOR_PUSH_DZ_M = 0.12, 0.185     # push radius from the hinge, height above the oven base
DOOR_DONE_RAD = 0.05                       # the predicate wants < 0.1 rad
HANDLE_OFF_M = np.array([-0.134, 0.0, 0.07])   # drawer unit -> hook point behind the closed drawer's bar
BOWL_GRASP_OFF_M = np.array([-0.046, 0.0, 0.037])
SINK_RELEASE_Z_M, SHELF_RELEASE_Z_M = 0.062, 0.192   # eef height above the fixture base at release
NOISE_POS_M, NOISE_ROT_RAD = 0.0015, 0.01


def _hand_yaw():
    c, s = math.cos(HAND_YAW_RAD), math.sin(HAND_YAW_RAD)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


HAND_R = _hand_yaw()


def rot_err(R, Rd):
    """Small rotation vector taking R to Rd (base frame)."""
    return 0.5 * sum(np.cross(R[:, i], Rd[:, i]) for i in range(3))


def ik_action(obs, target, yaw, grip, vmax_m=0.02, noise=None):
    """One 8-D action moving the eef toward target (world, m), hand pointing down at yaw (rad)."""
    q = np.asarray(obs["joint_pos"], float)
    T, J = panda_jacobian(q, TOOL_M)
    ep = np.asarray(target, float) - (BASE_M + T[:3, 3])
    n = np.linalg.norm(ep)
    if n > vmax_m:
        ep *= vmax_m / n
    er = rot_err(T[:3, :3] @ HAND_R, down(yaw))
    n = np.linalg.norm(er)
    if n > ROT_STEP_MAX_RAD:
        er *= ROT_STEP_MAX_RAD / n
    e = np.r_[ep, er] + (0 if noise is None else noise)
    Jp = J.T @ np.linalg.inv(J @ J.T + 1e-4 * np.eye(6))
    dq = Jp @ e + (np.eye(7) - Jp @ J) @ (NULL_GAIN * (RESET_JOINTS_RAD - q))
    a = dq / JOINT_DELTA_PER_STEP_RAD
    m = np.abs(a).max()
    return np.r_[a / m if m > 1 else a, grip]


# ---------------------------------------------------------------- phases
class Phase:
    """target(obs, st) -> (pos, yaw, grip). Ends after `steps` steps, when done(obs, st) holds, when the eef
    is within tol (m) of the target, or after max_steps. vmax in m per step; fine = contact phase."""
    def __init__(self, target, tol=0.005, steps=None, max_steps=80, vmax=0.02, done=None, fine=False):
        self.target, self.tol, self.steps, self.max_steps = target, tol, steps, max_steps
        self.vmax, self.done, self.fine = vmax, done, fine


def run_phases(phases, obs, st):
    st.setdefault("phase", 0)
    st.setdefault("k", 0)
    while st["phase"] < len(phases):
        ph = phases[st["phase"]]
        pos, yaw, grip = ph.target(obs, st)
        k, err = st["k"], np.linalg.norm(np.asarray(pos) - obs["eef_pos"])
        fin = k >= ph.steps if ph.steps is not None else (ph.done(obs, st) if ph.done else err < ph.tol)
        if fin or k >= ph.max_steps:
            st["phase"] += 1; st["k"] = 0; st.pop("anchor", None)
            st["final_grip"] = grip
            continue
        st["k"] = k + 1
        noise, rng = None, st.get("rng")
        if rng is not None:          # small human-like jitter, never on the gripper
            f = 0.5 if ph.fine else 1.0
            noise = np.r_[rng.normal(0, NOISE_POS_M * f, 3), rng.normal(0, NOISE_ROT_RAD * f, 3)]
        return ik_action(obs, pos, yaw, grip, ph.vmax, noise)
    st["done"] = True
    return np.r_[np.zeros(7), st.get("final_grip", OPEN)]


def here(o, st):
    return anchored(st, "p", lambda: o["eef_pos"].copy())


def hold(K, grip, yaw, n, fine=True):
    return Phase(lambda o, s: (here(o, s), yaw, grip), steps=K.i(n - 2, n + 2, n), fine=fine)


def rise(K, grip, yaw, dz):
    return Phase(lambda o, s: (here(o, s) + [0, 0, dz], yaw, grip), tol=0.01)


def travel(K, point_fn, yaw, grip, above):
    """Rise to a safe height, travel above point_fn(obs), descend to `above` over it."""
    def up(o, s):
        p = here(o, s)
        return np.r_[p[:2], max(p[2], SAFE_Z_M)]
    def over(o, s):
        g = point_fn(o)
        return np.r_[g[:2], max(SAFE_Z_M, g[2] + above)]
    return [Phase(lambda o, s: (up(o, s), yaw, grip), tol=0.015),
            Phase(lambda o, s: (over(o, s), yaw, grip), tol=0.015, max_steps=100),
            Phase(lambda o, s: (point_fn(o) + [0, 0, above], yaw, grip), tol=0.01)]


def fixture(o, name):
    return np.asarray(o["fixtures"][name], float)


# ---------------------------------------------------------------- tasks
def oven_phases(K):
    dz = K.u(-0.01, 0.01, 0.0)
    lead = K.u(0.25, 0.35, 0.3)              # start the sweep this far (rad) on the open side of the door
    rate = K.u(0.022, 0.034, 0.028)          # sweep speed, rad per step
    def hinge(o):
        return fixture(o, "oven")[:2] + HINGE_OFF_M
    def door(o):
        return float(o["joints"]["oven_door_joint"])
    def p(o, phi, c):
        d = np.array([-math.sin(phi), math.cos(phi)]); out = np.array([-math.cos(phi), -math.sin(phi)])
        return np.r_[hinge(o) + DOOR_R_M * d + c * out, fixture(o, "oven")[2] + DOOR_PUSH_DZ_M + dz]
    def phi0(o, s):
        return anchored(s, "phi0", lambda: door(o) + lead)
    def sweep(o, s):   # sweep round the hinge at `rate`, never more than `lead` + 0.1 ahead of the door
        phi = max(phi0(o, s) - rate * s["k"], -0.08, door(o) - lead - 0.1)
        return p(o, phi, 0.01), max(phi, 0.0), CLOSE
    start = lambda o: p(o, door(o) + lead, 0.04)
    return travel(K, start, 0.0, CLOSE, K.above) + [
        Phase(lambda o, s: (start(o), door(o) + lead, CLOSE), tol=0.005),
        Phase(sweep, max_steps=90, fine=True, done=lambda o, s: door(o) < DOOR_DONE_RAD and s["k"] > 5),
        Phase(lambda o, s: (here(o, s) + [-0.08, -0.04, 0.05], 0.0, CLOSE), tol=0.01),
    ]


def bowl_pick_phases(K):
    g_off = BOWL_GRASP_OFF_M + [0, K.u(-0.01, 0.01, 0.0), K.u(-0.004, 0.004, 0.0)]
    grasp = lambda o: obj(o, "white_bowl") + g_off
    Y = math.pi / 2
    return travel(K, grasp, Y, OPEN, K.above) + [
        Phase(lambda o, s: (grasp(o), Y, OPEN), max_steps=60, fine=True),
        hold(K, CLOSE, Y, 6),
        rise(K, CLOSE, Y, K.u(0.2, 0.24, 0.22)),
    ]


def bowl_place_phases(K, fixture_name, release_dz):
    dxy = np.array([K.u(-0.015, 0.015, 0.0), K.u(-0.015, 0.015, 0.0)])
    Y = math.pi / 2
    def centre(o):
        return fixture(o, fixture_name)[:2] + dxy
    def carry(o, s):   # the bowl's measured centre over the goal, at the height the lift reached
        z = anchored(s, "z", lambda: float(o["eef_pos"][2]))
        return np.r_[o["eef_pos"][:2] + centre(o) - obj(o, "white_bowl")[:2], z]
    def lower(o, s):
        return np.r_[o["eef_pos"][:2] + centre(o) - obj(o, "white_bowl")[:2],
                     fixture(o, fixture_name)[2] + release_dz]
    return [
        Phase(lambda o, s: (carry(o, s), Y, CLOSE), tol=0.01, max_steps=100),
        Phase(lambda o, s: (lower(o, s), Y, CLOSE), tol=0.006, max_steps=80, fine=True),
        hold(K, OPEN, Y, 8),
        Phase(lambda o, s: (here(o, s) + [-0.05, 0, K.u(0.08, 0.12, 0.1)], Y, OPEN), tol=0.01),
        hold(K, OPEN, Y, 10, fine=False),
    ]


def tea_bag_phases(K):
    hook_dy = K.u(-0.012, 0.012, 0.0)        # along the 8 cm handle bar
    tea_off = np.array([K.u(-0.005, 0.005, 0.0), K.u(-0.006, 0.006, 0.0), 0.03 + K.u(-0.003, 0.003, 0.0)])
    drop_off = np.array([K.u(-0.065, -0.035, -0.05), K.u(-0.02, 0.02, 0.0)])
    push_dy = K.u(-0.02, 0.02, 0.0)
    unit = lambda o: fixture(o, "drawer_unit")
    q = lambda o: float(o["joints"]["drawer_joint"])
    hook = lambda o: unit(o) + HANDLE_OFF_M + [-q(o), hook_dy, 0]
    tea = lambda o: obj(o, "tea_bag") + tea_off
    drop = lambda o: np.r_[unit(o)[0] - q(o) + drop_off[0], unit(o)[1] + drop_off[1], unit(o)[2] + 0.2]
    push = lambda o: np.r_[unit(o)[0] - 0.16 - q(o) - 0.035, unit(o)[1] + push_dy, unit(o)[2] + 0.07]
    pull_to = lambda o: np.r_[unit(o)[0] - 0.134 - 0.14, unit(o)[1] + hook_dy, unit(o)[2] + 0.07]
    return travel(K, hook, 0.0, CLOSE, K.above) + [
        Phase(lambda o, s: (hook(o), 0.0, CLOSE), fine=True),
        Phase(lambda o, s: (pull_to(o), 0.0, CLOSE), vmax=0.012, max_steps=60, fine=True),
        rise(K, CLOSE, 0.0, 0.1),
        Phase(lambda o, s: (tea(o) + [0, 0, K.above * 0.8], 0.0, OPEN), tol=0.01),
        Phase(lambda o, s: (tea(o), 0.0, OPEN), fine=True),
        hold(K, CLOSE, 0.0, 6),
        rise(K, CLOSE, 0.0, 0.17),
        Phase(lambda o, s: (drop(o), 0.0, CLOSE), tol=0.008),
        Phase(lambda o, s: (drop(o) - [0, 0, 0.12], 0.0, CLOSE), tol=0.006, fine=True),
        hold(K, OPEN, 0.0, 8),
        rise(K, OPEN, 0.0, 0.08),
        Phase(lambda o, s: (push(o) + [0, 0, 0.1], 0.0, CLOSE), tol=0.01),
        Phase(lambda o, s: (push(o), 0.0, CLOSE), fine=True),
        Phase(lambda o, s: (np.r_[unit(o)[0] - 0.175, push(o)[1:]], 0.0, CLOSE), vmax=0.012, max_steps=60,
              fine=True),
        Phase(lambda o, s: (here(o, s) + [-0.05, 0, 0.08], 0.0, OPEN), tol=0.01),
        hold(K, OPEN, 0.0, 5, fine=False),
    ]


def build(task, rng=None):
    """The phase list of one episode; rng (numpy Generator) draws the randomization knobs, None = nominal."""
    K = Knobs(rng)
    if task == "close_the_oven":
        phases = oven_phases(K)
    elif task == "put_the_tea_bag_in_the_drawer":
        phases = tea_bag_phases(K)
    elif task == "put_the_white_bowl_in_the_sink":
        phases = bowl_pick_phases(K) + bowl_place_phases(K, "sink", SINK_RELEASE_Z_M)
    elif task == "put_the_white_bowl_on_the_shelf":
        phases = bowl_pick_phases(K) + bowl_place_phases(K, "drawer_unit", SHELF_RELEASE_Z_M)
    else:
        raise KeyError(task)
    return vary(phases, rng) if rng is not None else phases


def vary(phases, rng):
    """Per-phase speed and pause length: a person is faster or slower in each movement."""
    for ph in phases:
        lo, hi = (0.85, 1.15) if ph.fine else (0.7, 1.3)
        ph.vmax *= float(rng.uniform(lo, hi))
        if ph.steps is not None and not ph.fine:
            ph.steps = max(1, int(round(ph.steps * float(rng.uniform(0.7, 1.4)))))
    return phases


def action(task_name, obs_dict, state_dict):
    """The next 8-D action of task_name's script (state_dict: one per episode, owned by the caller)."""
    phases = state_dict.get("phases") or state_dict.setdefault("phases", build(task_name, state_dict.get("rng")))
    return run_phases(phases, obs_dict, state_dict)
