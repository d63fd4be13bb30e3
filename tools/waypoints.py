"""Scripted closed-loop waypoint experts for the libero_goal scene (sim/scenes/libero_goal.xml).

Pure python + numpy (no mujoco import).  Usage:

    state = {}
    a = action(task_name, obs, state)     # np.ndarray(7): OSC_POSE delta (x0.05 m, x0.5 rad) + gripper

obs keys (world frame): eef_pos (3,), eef_quat (4, wxyz), gripper_opening_m float,
objects {bowl, plate, cream_cheese, wine_bottle: (7,) pos + quat wxyz, pos = bottom centre of the object},
fixtures {cabinet, stove, wine_rack: (3,) body position}, joints {drawer_top_joint, drawer_middle_joint,
drawer_bottom_joint, stove_knob_joint: float}.  state is a mutable dict owned by the caller (start with {}
per episode); the driver keeps its phase there.  state["done"] becomes True once the script has finished.

The drivers close the loop on the measured eef pose and object poses each control step (20 Hz).  They
assume the fixture yaws of the scene (cabinet and wine rack yaw pi, stove yaw 0) and the fixture geometry
constants below (they must match the XML).

Supported tasks (names; LIBERO-Goal ids) and measured success over 10 seeds (random layouts uniform in the
DESIGN.md layout boxes, 10 zero-action warm-up steps, numpy reference controller, Euler/pyramidal):
    open_middle_drawer 10/10, turn_on_stove 10/10, bowl_on_plate 10/10, bowl_on_stove 10/10,
    bowl_on_cabinet 10/10, cream_cheese_in_bowl 10/10, wine_bottle_on_rack 10/10,
    wine_bottle_on_cabinet 10/10, open_top_drawer_bowl_inside 10/10 (predicate holds at step 300; the
    final retreat is cut by the 300-step limit), push_plate_front_stove 3/10 (the -x push stalls; needs work).
Strategies: drawers are pulled by hooking the closed fingers behind the handle bar; the stove knob lever is
pushed round by the closed fingers; the bowl is held by its +x wall (gripper yawed 90 deg); cream cheese
and the bottle neck are pinched top-down; the plate is pushed +y (yaw 90) then -x.
"""
import math
import numpy as np

TASKS = {
    "open_middle_drawer": "open the middle drawer of the cabinet",
    "open_top_drawer_put_bowl_inside": "open the top drawer and put the bowl inside",
    "push_plate_to_front_of_stove": "push the plate to the front of the stove",
    "put_bowl_on_plate": "put the bowl on the plate",
    "put_bowl_on_stove": "put the bowl on the stove",
    "put_bowl_on_top_of_cabinet": "put the bowl on top of the cabinet",
    "put_cream_cheese_in_bowl": "put the cream cheese in the bowl",
    "put_wine_bottle_on_rack": "put the wine bottle on the rack",
    "put_wine_bottle_on_top_of_cabinet": "put the wine bottle on top of the cabinet",
    "turn_on_stove": "turn on the stove",
}
SUCCESS = {"open_middle_drawer": 10, "turn_on_stove": 10, "put_bowl_on_plate": 10, "put_bowl_on_stove": 10,
           "put_bowl_on_top_of_cabinet": 10, "put_cream_cheese_in_bowl": 10, "put_wine_bottle_on_rack": 10,
           "put_wine_bottle_on_top_of_cabinet": 10, "open_top_drawer_put_bowl_inside": 10, "push_plate_to_front_of_stove": 3}  # of 10

# ---------------------------------------------------------------- scene geometry (must match the XML)
TABLE_Z = 0.9
CAB_H = 0.24
CAB_SLOT = (CAB_H - 0.02) / 3.0
DRAWER_Z0 = {"bottom": 0.01, "middle": 0.01 + CAB_SLOT, "top": 0.01 + 2 * CAB_SLOT}   # slot bottoms
DRAWER_H = CAB_SLOT - 0.012
HANDLE_LY = {"top": 0.07, "middle": -0.07, "bottom": 0.07}    # cabinet-local y of handle centres
HOOK_LX = 0.1255                                              # cabinet-local x between front and handle bar
KNOB_OFF = np.array([0.065, -0.05, 0.04])                     # stove-local knob axis position
KNOB_LEVER_Z = 0.03
BURNER_OFF = np.array([-0.015, 0.015, 0.048])                 # burner top centre (stove frame)
RACK_FLOOR = 0.012
BOWL_WALL_X = 0.046          # bowl centre -> +x wall (grasped, gripper yawed 90 deg)
BOWL_GRASP_Z = 0.045         # eef height above bowl bottom when holding the rim
BOWL_YAW = math.pi / 2
BOWL_H = 0.052
PLATE_HALF, PLATE_H = 0.05, 0.016
CHEESE_GRASP_Z = 0.03
BOTTLE_GRASP_Z = 0.19        # neck
OPEN, CLOSE = -1.0, 1.0


# ---------------------------------------------------------------- small math
def quat2mat(q):
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def mat2axisangle(R):
    c = np.clip((np.trace(R) - 1) / 2, -1, 1)
    ang = math.acos(c)
    if ang < 1e-9:
        return np.zeros(3)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = np.linalg.norm(v)
    if s < 1e-9:  # ~pi: take the eigenvector
        w, V = np.linalg.eigh((R + R.T) / 2)
        return V[:, np.argmax(w)] * ang
    return v / s * ang


def down(yaw=0.0):
    """gripper pointing down, finger axis along world -y rotated by yaw."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])


def servo(obs, target, yaw=0.0, grip=OPEN, gain=2.0, vmax=0.6, rgain=1.5):
    a = np.zeros(7)
    dp = (np.asarray(target, float) - obs["eef_pos"]) / 0.05 * gain
    n = np.max(np.abs(dp))
    if n > vmax:
        dp *= vmax / n
    a[:3] = dp
    R = quat2mat(obs["eef_quat"])
    w = mat2axisangle(down(yaw) @ R.T) / 0.5 * rgain
    a[3:6] = np.clip(w, -0.6, 0.6)
    a[6] = grip
    return a


# ---------------------------------------------------------------- geometry helpers
def cab_to_world(obs, local):
    c = obs["fixtures"]["cabinet"]                 # yaw pi: (x, y) -> (-x, -y)
    return np.array([c[0] - local[0], c[1] - local[1], c[2] + local[2]])


def hook_point(obs, drawer):
    q = obs["joints"][f"drawer_{drawer}_joint"]
    return cab_to_world(obs, [HOOK_LX + q, HANDLE_LY[drawer], DRAWER_Z0[drawer] + 0.006 + DRAWER_H / 2])


def knob_axis(obs):
    return obs["fixtures"]["stove"] + KNOB_OFF


def obj(obs, name):
    return np.asarray(obs["objects"][name][:3], float)


# ---------------------------------------------------------------- phase machinery
class Phase:
    """target(obs, st) -> (pos, yaw, grip); done(obs, st, err) -> bool; max steps."""
    def __init__(self, target, tol=0.01, steps=None, max_steps=80, vmax=0.6, gain=2.0, done=None, min_steps=0):
        self.target, self.tol, self.steps, self.max_steps = target, tol, steps, max_steps
        self.vmax, self.gain, self.done, self.min_steps = vmax, gain, done, min_steps


def run_phases(phases, obs, st):
    if "phase" not in st:
        st.update(phase=0, k=0)
    while st["phase"] < len(phases):
        ph = phases[st["phase"]]
        pos, yaw, grip = ph.target(obs, st)
        err = np.linalg.norm(np.asarray(pos) - obs["eef_pos"])
        k = st["k"]
        if ph.steps is not None:
            fin = k >= ph.steps
        elif ph.done is not None:
            fin = ph.done(obs, st, err) and k >= ph.min_steps
        else:
            fin = err < ph.tol and k >= ph.min_steps
        if fin or k >= ph.max_steps:
            st["phase"] += 1; st["k"] = 0; st.pop("anchor", None)
            continue
        st["k"] = k + 1
        return servo(obs, pos, yaw, grip, gain=ph.gain, vmax=ph.vmax)
    st["done"] = True
    return np.zeros(7) + np.array([0, 0, 0, 0, 0, 0, st.get("final_grip", OPEN)])


def anchored(st, key, fn):
    """remember a value computed at phase start (e.g. the xy where a lift began)."""
    if "anchor" not in st:
        st["anchor"] = fn()
    return st["anchor"]


# ---------------------------------------------------------------- reusable pick & place
def pick_phases(grasp_fn, yaw=0.0, above=0.12, lift_to=None):
    """grasp_fn(obs) -> eef grasp position.  lift_to: absolute eef z after grasping."""
    def transit(o, s):   # first travel horizontally at (at least) the current height
        z = anchored(s, "z", lambda: float(o["eef_pos"][2]))
        g = grasp_fn(o)
        return np.array([g[0], g[1], max(z, g[2] + above)])
    return [
        Phase(lambda o, s: (transit(o, s), yaw, OPEN), tol=0.02),
        Phase(lambda o, s: (grasp_fn(o) + [0, 0, above], yaw, OPEN), tol=0.015),
        Phase(lambda o, s: (grasp_fn(o), yaw, OPEN), tol=0.006, vmax=0.3, max_steps=40),
        Phase(lambda o, s: (grasp_fn(o), yaw, CLOSE), steps=6),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy())[:2].tolist() + [lift_to(o)], yaw, CLOSE),
              tol=0.02, vmax=0.5),
    ]


def place_phases(name, dest_fn, carry_z_fn, yaw=0.0, release_above=0.01, retreat=0.1):
    """move object `name` so its body origin reaches dest_fn(obs) (+release_above), closed loop on the object."""
    def carry(o, s):
        d = dest_fn(o); p = obj(o, name)
        t = o["eef_pos"] + (d - p)
        t[2] = carry_z_fn(o)
        return t
    def lower(o, s):
        d = dest_fn(o) + [0, 0, release_above]
        return o["eef_pos"] + (d - obj(o, name))
    def xy_ok(o, s, err):
        d = dest_fn(o); p = obj(o, name)
        return np.linalg.norm((d - p)[:2]) < 0.008 and abs(o["eef_pos"][2] - carry_z_fn(o)) < 0.03
    def low_ok(o, s, err):
        d = dest_fn(o) + [0, 0, release_above]
        return abs((d - obj(o, name))[2]) < 0.008 and np.linalg.norm((d - obj(o, name))[:2]) < 0.012
    return [
        Phase(lambda o, s: (carry(o, s), yaw, CLOSE), done=xy_ok, vmax=0.5, max_steps=100),
        Phase(lambda o, s: (lower(o, s), yaw, CLOSE), done=low_ok, vmax=0.3, max_steps=60),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy()), yaw, OPEN), steps=8),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy()) + [0, 0, retreat], yaw, OPEN),
              tol=0.02, max_steps=30),
    ]


def bowl_grasp(o):
    return obj(o, "bowl") + [BOWL_WALL_X, 0, BOWL_GRASP_Z]


# ---------------------------------------------------------------- tasks
def drawer_phases(drawer, target_q=0.17):
    def above(o, s):
        return hook_point(o, drawer) + [0, 0, 0.12]
    def pulled(o, s, err):
        return o["joints"][f"drawer_{drawer}_joint"] >= target_q
    def pull(o, s):
        h = hook_point(o, drawer)
        return np.array([h[0] - 0.05, h[1], h[2]])
    return [
        Phase(lambda o, s: (o["eef_pos"], 0.0, CLOSE), steps=5),
        Phase(lambda o, s: (above(o, s), 0.0, CLOSE), tol=0.012),
        Phase(lambda o, s: (hook_point(o, drawer), 0.0, CLOSE), tol=0.006, vmax=0.3, max_steps=50),
        Phase(lambda o, s: (pull(o, s), 0.0, CLOSE), done=pulled, vmax=1.0, max_steps=80),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy()) + [-0.02, 0, 0.12], 0.0, CLOSE),
              tol=0.02, max_steps=30),
    ]


def stove_phases(target=0.95):
    R, D = 0.035, 0.02
    def at(o, th, d=D):
        k = knob_axis(o)
        u = np.array([-math.cos(th), -math.sin(th), 0.0]); t = np.array([math.sin(th), -math.cos(th), 0.0])
        return k + R * u - d * t + [0, 0, KNOB_LEVER_Z + 0.005]
    def push(o, s):
        th = o["joints"]["stove_knob_joint"]
        return at(o, min(th + 0.35, target + 0.2), d=0.012)
    return [
        Phase(lambda o, s: (o["eef_pos"], 0.0, CLOSE), steps=5),
        Phase(lambda o, s: (at(o, 0.0, 0.03) + [0, 0, 0.1], 0.0, CLOSE), tol=0.012),
        Phase(lambda o, s: (at(o, 0.0, 0.03), 0.0, CLOSE), tol=0.006, vmax=0.3, max_steps=50),
        Phase(lambda o, s: (push(o, s), 0.0, CLOSE), vmax=0.3, max_steps=80,
              done=lambda o, s, e: o["joints"]["stove_knob_joint"] >= target),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy()) + [0, 0, 0.1], 0.0, CLOSE),
              tol=0.02, max_steps=30),
    ]


def push_plate_phases():
    Z = TABLE_Z + 0.03
    GOAL = None
    def goal(o):
        return np.array([-0.05, 0.21])
    gap = PLATE_HALF + 0.014
    def behind_y(o, s):               # pusher on the plate's -y side, hand yawed 90 deg
        p = obj(o, "plate")
        return np.array([p[0], p[1] - gap - 0.004, Z])
    def push_y(o, s):
        p = obj(o, "plate")
        return np.array([p[0], min(p[1], goal(o)[1]) - gap + 0.02, Z])
    def behind_x(o, s):
        p = obj(o, "plate")
        return np.array([p[0] + gap + 0.02, p[1], Z])
    def push_x(o, s):
        p = obj(o, "plate")
        return np.array([max(p[0], goal(o)[0]) + gap - 0.02, goal(o)[1], Z])
    return [
        Phase(lambda o, s: (o["eef_pos"], math.pi / 2, CLOSE), steps=8),
        Phase(lambda o, s: (behind_y(o, s) + [0, 0, 0.1], math.pi / 2, CLOSE), tol=0.012),
        Phase(lambda o, s: (behind_y(o, s), math.pi / 2, CLOSE), tol=0.006, vmax=0.3, max_steps=50),
        Phase(lambda o, s: (push_y(o, s), math.pi / 2, CLOSE), vmax=0.35, max_steps=100,
              done=lambda o, s, e: obj(o, "plate")[1] >= goal(o)[1] - 0.004),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy()) + [0, -0.02, 0.08], math.pi / 2, CLOSE),
              tol=0.02, max_steps=30),
        Phase(lambda o, s: (behind_x(o, s) + [0, 0, 0.08], 0.0, CLOSE), tol=0.012),
        Phase(lambda o, s: (behind_x(o, s), 0.0, CLOSE), tol=0.006, vmax=0.3, max_steps=50),
        Phase(lambda o, s: (push_x(o, s), 0.0, CLOSE), vmax=0.35, max_steps=100,
              done=lambda o, s, e: obj(o, "plate")[0] <= goal(o)[0] + 0.004),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy()) + [0.02, 0, 0.1], 0.0, CLOSE),
              tol=0.02, max_steps=30),
    ]


def build(task):
    T = TABLE_Z
    if task == "open_middle_drawer":
        return drawer_phases("middle")
    if task == "turn_on_stove":
        return stove_phases()
    if task == "push_plate_to_front_of_stove":
        return push_plate_phases()
    if task == "put_bowl_on_plate":
        return pick_phases(bowl_grasp, yaw=BOWL_YAW, lift_to=lambda o: T + 0.15) + place_phases(
            "bowl", lambda o: obj(o, "plate") + [0, 0, PLATE_H], lambda o: T + 0.15, yaw=BOWL_YAW)
    if task == "put_bowl_on_stove":
        return pick_phases(bowl_grasp, yaw=BOWL_YAW, lift_to=lambda o: T + 0.17) + place_phases(
            "bowl", lambda o: o["fixtures"]["stove"] + BURNER_OFF, lambda o: T + 0.17, yaw=BOWL_YAW)
    if task == "put_bowl_on_top_of_cabinet":
        return pick_phases(bowl_grasp, yaw=BOWL_YAW, lift_to=lambda o: T + CAB_H + 0.1) + place_phases(
            "bowl", lambda o: cab_to_world(o, [0.03, -0.0, CAB_H]), lambda o: T + CAB_H + 0.1, yaw=BOWL_YAW)
    if task == "put_cream_cheese_in_bowl":
        return pick_phases(lambda o: obj(o, "cream_cheese") + [0, 0, CHEESE_GRASP_Z],
                           lift_to=lambda o: T + 0.16) + place_phases(
            "cream_cheese", lambda o: obj(o, "bowl") + [0, 0, 0.008], lambda o: T + 0.16, release_above=0.03)
    if task == "put_wine_bottle_on_rack":
        return pick_phases(lambda o: obj(o, "wine_bottle") + [0, 0, BOTTLE_GRASP_Z],
                           lift_to=lambda o: T + 0.16 + BOTTLE_GRASP_Z) + place_phases(
            "wine_bottle", lambda o: o["fixtures"]["wine_rack"] + [0, 0, RACK_FLOOR],
            lambda o: T + 0.16 + BOTTLE_GRASP_Z)
    if task == "put_wine_bottle_on_top_of_cabinet":
        return pick_phases(lambda o: obj(o, "wine_bottle") + [0, 0, BOTTLE_GRASP_Z],
                           lift_to=lambda o: T + CAB_H + 0.05 + BOTTLE_GRASP_Z) + place_phases(
            "wine_bottle", lambda o: cab_to_world(o, [0.04, 0.0, CAB_H]),
            lambda o: T + CAB_H + 0.05 + BOTTLE_GRASP_Z)
    if task == "open_top_drawer_put_bowl_inside":
        def dest(o):
            q = o["joints"]["drawer_top_joint"]
            return cab_to_world(o, [q + 0.015, 0.0, DRAWER_Z0["top"] + 0.006 + 0.006])
        return drawer_phases("top", target_q=0.195) + pick_phases(
            bowl_grasp, yaw=BOWL_YAW, lift_to=lambda o: T + CAB_H + 0.06) + place_phases(
            "bowl", dest, lambda o: T + CAB_H + 0.06, yaw=BOWL_YAW)
    raise KeyError(task)


def action(task_name, obs_dict, state_dict):
    if "phases" not in state_dict:
        state_dict["phases"] = build(task_name)
    return run_phases(state_dict["phases"], obs_dict, state_dict)
