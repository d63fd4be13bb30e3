r"""Scripted closed-loop waypoint experts for the libero_goal scene (sim/scenes/libero_goal.xml).

Pure python + numpy (no mujoco import).  Usage:

    state = {}                            # or {"rng": np.random.default_rng(seed)} for varied demos
    a = action(task_name, obs, state)     # np.ndarray(7): OSC_POSE delta (x0.05 m, x0.5 rad) + gripper

obs keys (world frame): eef_pos (3,), eef_quat (4, wxyz), gripper_opening_m float,
objects {bowl, plate, cream_cheese, wine_bottle: (7,) pos + quat wxyz, pos = bottom centre of the object},
fixtures {cabinet, stove, wine_rack: (3,) body position}, joints {drawer_top_joint, drawer_middle_joint,
drawer_bottom_joint, stove_knob_joint: float}  (simbus.obs_dict(observation) builds it).  state is a
mutable dict owned by the caller (a fresh one per episode); the driver keeps its phase there.
state["done"] becomes True once the script has finished (incl. its retreat); the caller then holds still
(zero motion, gripper as left) for ~10 steps.

The drivers close the loop on the measured eef pose and object poses each control step (20 Hz).  They
assume the fixture yaws of the scene (cabinet and wine rack yaw pi, stove yaw 0) and the fixture geometry
constants below (they must match the XML).

Supported tasks (the sim's task names, TASKS maps name -> instruction): open_middle_drawer,
open_top_drawer_put_bowl_inside, push_plate_to_front_of_stove, put_bowl_on_plate, put_bowl_on_stove,
put_bowl_on_top_of_cabinet, put_cream_cheese_in_bowl, put_wine_bottle_on_rack,
put_wine_bottle_on_top_of_cabinet, turn_on_stove.
Strategies: drawers are pulled by hooking the closed fingers behind the handle bar; the stove knob lever is
pushed round by the closed fingers; the bowl is held by its +x wall (gripper yawed 90 deg); cream cheese
and the bottle neck are pinched top-down.  push_plate: the cream cheese sits between the plate and the
stove-front region and the arm cannot reach the plate's +x side at the goal's y (so no plain -x push), so
the closed fingers first push the cheese ~7 cm -x out of the way, then push the plate from its -y face
diagonally (-x, +y; the pads' friction drags it sideways) straight into the region, re-aiming every step
at the goal from the measured plate position; the hand is tilted ~14 deg (fingertips toward -y) for
this push so the forearm stays clear of the cabinet when the cabinet is laid out close.  Made for
imitation: the transit from the cheese to the plate runs 10 cm above the push height (a policy that
descends early still clears the 16 mm plate), and each push starts at a random height up to 12-15 mm
above its push height and descends while pushing, so the demos show the height correction a policy
needs (pads that push too high ride over the plate rim or tip the cheese: the base policy's failures).

Randomization (demonstration variety): if state contains "rng" (a numpy Generator, seeded per episode by
the caller) the phase list is built with random knobs, drawn once at build time in a fixed order, and
every step then draws action noise from the same rng, so the same rng seed gives the same episode:
  - approach / contact offsets: bowl grasp point along the wall +-1.5 cm, drawer hook along the handle
    +-1.2 cm, cream cheese grasp +-1 cm (x) / +-3 mm (y) / +-4 mm (z), bottle neck height +-8 mm, push
    contact points and the plate's goal point (+-5 / +-7 mm), push start heights (0-12 / 0-15 mm),
    place targets (+-4 mm rack .. +-1.5 cm);
  - pre-grasp / pre-contact height 9-15 cm, carry heights +-2 cm, retreat length +-20 %;
  - per-phase speed: vmax and gain each x U(0.7, 1.3) (contact phases x U(0.85, 1.15); the long
    open_top_drawer_put_bowl_inside task x U(0.9, 1.3) so it always ends within 300 steps);
  - pause lengths: initial hold 3-7 steps, gripper close 5-8, release 6-10 (fixed-length free phases x
    U(0.6, 1.5));
  - Gaussian action noise, sigma 0.03 on xyz and 0.02 on rotation (halved in contact phases), never on
    the gripper.
Without "rng" every knob takes its nominal value (deterministic).

Measured through the C++ daemon (build/resteer-sim, 8 envs, warm-up 10, step limit 300, seeds 0..49 per
task, episode = script incl. retreat + 10 settle steps; success = the task predicate at the end):

    task                               nominal         randomized
                                       succ  steps     succ  steps
    open_middle_drawer                 50/50  119      50/50  122
    open_top_drawer_put_bowl_inside    50/50  252      50/50  243   (max 262 steps)
    push_plate_to_front_of_stove       50/50  194      50/50  195
    put_bowl_on_plate                  50/50  146      50/50  149
    put_bowl_on_stove                  50/50  175      50/50  179
    put_bowl_on_top_of_cabinet         50/50  183      50/50  190
    put_cream_cheese_in_bowl           50/50  157      50/50  159
    put_wine_bottle_on_rack            50/50  156      50/50  161
    put_wine_bottle_on_top_of_cabinet  50/50  154      50/50  164
    turn_on_stove                      50/50   94      50/50   95

Reproduce (private multicast in a network namespace; add --randomize for the second column):

    unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' \
        sh .venv/bin/python bench/expert_success.py --seeds 50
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
SUCCESS = {t: 50 for t in TASKS}   # of 50 seeds through the daemon, nominal and randomized (see above)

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
    Rd = yaw if isinstance(yaw, np.ndarray) else down(yaw)     # a yaw angle or a full target rotation
    w = mat2axisangle(Rd @ R.T) / 0.5 * rgain
    a[3:6] = np.clip(w, -0.6, 0.6)
    a[6] = grip
    return a


def tilted(yaw, tilt):
    """down(yaw) with the approach axis tilted by `tilt` rad toward world -y (fingertips reach further -y
    than the wrist: keeps the forearm off the cabinet when pushing from the plate's -y side)."""
    c, s = math.cos(tilt), math.sin(tilt)
    return np.array([[1, 0, 0], [0, c, s], [0, -s, c]]) @ down(yaw)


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
class Knobs:
    """Randomization knobs of one episode.  rng=None: every knob takes its nominal value (deterministic)."""
    def __init__(self, rng=None):
        self.rng = rng
        self.above = self.u(0.09, 0.15, 0.12)        # pre-grasp / pre-contact height above the target

    def u(self, lo, hi, nominal=None):
        if self.rng is None:
            return (lo + hi) / 2 if nominal is None else nominal
        return float(self.rng.uniform(lo, hi))

    def i(self, lo, hi, nominal):
        return nominal if self.rng is None else int(self.rng.integers(lo, hi + 1))


class Phase:
    """target(obs, st) -> (pos, yaw, grip); done(obs, st, err) -> bool; max steps.
    fine=True marks contact-critical phases (narrower speed randomization, less action noise)."""
    def __init__(self, target, tol=0.01, steps=None, max_steps=80, vmax=0.6, gain=2.0, done=None, min_steps=0,
                 fine=False, press=None):
        self.press = press           # not None: z action fixed at -press (push down on what is below)
        self.target, self.tol, self.steps, self.max_steps = target, tol, steps, max_steps
        self.vmax, self.gain, self.done, self.min_steps, self.fine = vmax, gain, done, min_steps, fine


NOISE_POS, NOISE_ROT = 0.03, 0.02      # action-noise sigma (action units) with randomization on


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
        if ph.press is not None:
            pos = np.array([pos[0], pos[1], obs["eef_pos"][2]])
        a = servo(obs, pos, yaw, grip, gain=ph.gain, vmax=ph.vmax)
        if ph.press is not None:
            a[2] = -ph.press
        rng = st.get("rng")
        if rng is not None:          # small human-like jitter, never on the gripper
            f = 0.5 if ph.fine else 1.0
            a[:3] += rng.normal(0.0, NOISE_POS * f, 3)
            a[3:6] += rng.normal(0.0, NOISE_ROT * f, 3)
            a[:6] = np.clip(a[:6], -1.0, 1.0)
        return a
    st["done"] = True
    return np.zeros(7) + np.array([0, 0, 0, 0, 0, 0, st.get("final_grip", OPEN)])


def anchored(st, key, fn):
    """remember a value computed at phase start (e.g. the xy where a lift began)."""
    a = st.setdefault("anchor", {})
    if key not in a:
        a[key] = fn()
    return a[key]


# ---------------------------------------------------------------- reusable pick & place
def pick_phases(K, grasp_fn, yaw=0.0, lift_to=None, fast=False):
    """grasp_fn(obs) -> eef grasp position.  lift_to: absolute eef z after grasping.
    fast: quicker transit/descent and the lift hands over to the carry 5 cm below lift_to (long tasks)."""
    above = K.above * (0.75 if fast else 1.0)
    vt, vd = (0.8, 0.4) if fast else (0.6, 0.3)
    lift_done = (lambda o, s, e: o["eef_pos"][2] > lift_to(o) - 0.05) if fast else None
    def transit(o, s):   # first travel horizontally at (at least) the current height
        z = anchored(s, "z", lambda: float(o["eef_pos"][2]))
        g = grasp_fn(o)
        return np.array([g[0], g[1], max(z, g[2] + above)])
    return [
        Phase(lambda o, s: (transit(o, s), yaw, OPEN), tol=0.02, vmax=vt),
        Phase(lambda o, s: (grasp_fn(o) + [0, 0, above], yaw, OPEN), tol=0.015, vmax=vt),
        Phase(lambda o, s: (grasp_fn(o), yaw, OPEN), tol=0.006, vmax=vd, max_steps=40, fine=True),
        Phase(lambda o, s: (grasp_fn(o), yaw, CLOSE), steps=K.i(5, 8, 6), fine=True),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy())[:2].tolist() + [lift_to(o)], yaw, CLOSE),
              tol=0.02, vmax=0.5, done=lift_done),
    ]


def place_phases(K, name, dest_fn, carry_z_fn, yaw=0.0, release_above=0.01, retreat=0.1, vcarry=0.5):
    """move object `name` so its body origin reaches dest_fn(obs) (+release_above), closed loop on the object."""
    retreat = K.u(retreat * 0.8, retreat * 1.2, retreat)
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
        Phase(lambda o, s: (carry(o, s), yaw, CLOSE), done=xy_ok, vmax=vcarry, max_steps=100),
        Phase(lambda o, s: (lower(o, s), yaw, CLOSE), done=low_ok, vmax=0.3, max_steps=60, fine=True),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy()), yaw, OPEN), steps=K.i(6, 10, 8),
              fine=True),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy()) + [0, 0, retreat], yaw, OPEN),
              tol=0.02, max_steps=30),
    ]


def bowl_grasp_fn(K):
    dy = K.u(-0.015, 0.015, 0.0)             # along the gripped +x wall (10 cm long)
    return lambda o: obj(o, "bowl") + [BOWL_WALL_X, dy, BOWL_GRASP_Z]


# ---------------------------------------------------------------- tasks
def drawer_phases(K, drawer, target_q=0.17, fast=False):
    dy = K.u(-0.012, 0.012, 0.0)             # along the 6 cm handle bar
    def hook(o):
        return hook_point(o, drawer) + [0, dy, 0]
    def pulled(o, s, err):
        return o["joints"][f"drawer_{drawer}_joint"] >= target_q
    def pull(o, s):
        h = hook(o)
        return np.array([h[0] - 0.05, h[1], h[2]])
    return [
        Phase(lambda o, s: (o["eef_pos"], 0.0, CLOSE), steps=K.i(3, 7, 5)),
        Phase(lambda o, s: (hook(o) + [0, 0, K.above * (0.75 if fast else 1.0)], 0.0, CLOSE), tol=0.012,
              vmax=0.8 if fast else 0.6),
        Phase(lambda o, s: (hook(o), 0.0, CLOSE), tol=0.006, vmax=0.4 if fast else 0.3, max_steps=50, fine=True),
        Phase(lambda o, s: (pull(o, s), 0.0, CLOSE), done=pulled, vmax=1.0, max_steps=80, fine=True),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy()) + [-0.02, 0, 0.12], 0.0, CLOSE),
              tol=0.02, max_steps=30, done=(lambda o, s, e: e < 0.05) if fast else None),
    ]


def stove_phases(K, target=0.95):
    R, D = 0.035, 0.02
    dz = K.u(-0.003, 0.003, 0.0)
    def at(o, th, d=D):
        k = knob_axis(o)
        u = np.array([-math.cos(th), -math.sin(th), 0.0]); t = np.array([math.sin(th), -math.cos(th), 0.0])
        return k + R * u - d * t + [0, 0, KNOB_LEVER_Z + 0.005 + dz]
    def push(o, s):
        th = o["joints"]["stove_knob_joint"]
        return at(o, min(th + 0.35, target + 0.2), d=0.012)
    return [
        Phase(lambda o, s: (o["eef_pos"], 0.0, CLOSE), steps=K.i(3, 7, 5)),
        Phase(lambda o, s: (at(o, 0.0, 0.03) + [0, 0, K.above * 0.85], 0.0, CLOSE), tol=0.012),
        Phase(lambda o, s: (at(o, 0.0, 0.03), 0.0, CLOSE), tol=0.006, vmax=0.3, max_steps=50, fine=True),
        Phase(lambda o, s: (push(o, s), 0.0, CLOSE), vmax=0.3, max_steps=80, fine=True,
              done=lambda o, s, e: o["joints"]["stove_knob_joint"] >= target),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy()) + [0, 0, 0.1], 0.0, CLOSE),
              tol=0.02, max_steps=30),
    ]


def push_plate_phases(K):
    """The cream cheese sits between the plate and the goal region (and the arm cannot reach the plate's +x
    side at the goal's y to push it -x), so: 1) push the cream cheese ~7 cm -x out of the way (pusher on its
    +x face), 2) push the plate from its -y face diagonally (-x, +y; inside the pad friction cone) straight
    to the stove-front region, closed loop: each step the pusher re-aims behind the plate along
    u = unit(goal - plate)."""
    YT = tilted(math.pi / 2, K.u(0.2, 0.3, 0.25))
    Y = math.pi / 2                                # hand yawed 90 deg all along (keeps the arm posture)
    Z = TABLE_Z + 0.025 + 0.006                    # pad tips ~6 mm above the table
    G = np.array([K.u(-0.037, -0.027, -0.032), K.u(0.203, 0.217, 0.21)])
    CX = -0.128                                    # cheese centre x after its push (+x face < -0.098)
    cdy = K.u(-0.008, 0.008, 0.0)
    CG = 0.03 + 0.015                              # cheese centre -> pusher centre (x)
    LIFT = 0.10                                    # transit height over Z: early descents still clear the plate
    DZ = K.u(0.0, 0.012, 0.0)                      # the push starts this high and descends to Z while pushing
                                                   # (demos of the height correction: pads too high ride over the rim)
    DZ_CHEESE = K.u(0.0, 0.015, 0.0)               # likewise for the cheese push (the box is 36 mm tall)
    def ch_behind(o, s):
        c = obj(o, "cream_cheese"); return np.array([c[0] + CG + 0.008, c[1] + cdy, Z])
    def ch_push(o, s):
        c = obj(o, "cream_cheese"); return np.array([max(c[0], CX) + CG - 0.02, c[1] + cdy, Z])
    def u_of(o):
        d = G - obj(o, "plate")[:2]; return d / max(np.linalg.norm(d), 1e-9)
    PG = PLATE_HALF + 0.014                        # plate centre -> pusher centre (y)
    def pl_behind(o, s, back=0.008):
        p = obj(o, "plate")[:2]; return np.array([p[0], p[1] - PG - back, Z])
    def pl_push(o, s):   # pusher at the centre of the -y face, moving along u (sticking contact drags x)
        p = obj(o, "plate")[:2]; d = G - p; n = np.linalg.norm(d); u = d / max(n, 1e-9)
        return np.array([p[0] + u[0] * min(0.02, n + 0.004), p[1] - PG + u[1] * min(0.02, n + 0.004), Z])
    def at_goal(o, s, e):
        p = obj(o, "plate")
        return np.linalg.norm(G - p[:2]) < 0.006 or (-0.042 < p[0] < -0.022 and 0.195 < p[1] < 0.228)
    return [
        Phase(lambda o, s: (o["eef_pos"], Y, CLOSE), steps=K.i(3, 7, 5)),
        Phase(lambda o, s: (ch_behind(o, s) + [0, 0, K.above * 0.7], Y, CLOSE), tol=0.015, vmax=0.7),
        Phase(lambda o, s: (ch_behind(o, s) + [0, 0, DZ_CHEESE], Y, CLOSE), tol=0.009, vmax=0.4, max_steps=30,
              fine=True),
        Phase(lambda o, s: (ch_push(o, s), Y, CLOSE), vmax=0.35, max_steps=50, fine=True,
              done=lambda o, s, e: obj(o, "cream_cheese")[0] <= CX + 0.003),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy()) + [0.01, 0, LIFT], Y, CLOSE),
              tol=0.015, max_steps=25),
        Phase(lambda o, s: (pl_behind(o, s, 0.014) + [0, 0, LIFT], YT, CLOSE), tol=0.015, vmax=0.7),
        Phase(lambda o, s: (pl_behind(o, s, 0.012) + [0, 0, 0.03], YT, CLOSE), tol=0.006, vmax=0.4, max_steps=30,
              fine=True),
        Phase(lambda o, s: (pl_behind(o, s) + [0, 0, DZ], YT, CLOSE), tol=0.009, vmax=0.4, max_steps=30, fine=True),
        Phase(lambda o, s: (pl_push(o, s), YT, CLOSE), vmax=0.35, max_steps=90, fine=True, done=at_goal),
        Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy()) + [0, -0.02, 0.1], Y, CLOSE),
              tol=0.02, max_steps=30),
    ]


def build(task, rng=None):
    """The phase list of one episode; rng (numpy Generator) draws the randomization knobs, None = nominal."""
    K = Knobs(rng)
    T = TABLE_Z
    if task == "open_middle_drawer":
        phases = drawer_phases(K, "middle")
    elif task == "turn_on_stove":
        phases = stove_phases(K)
    elif task == "push_plate_to_front_of_stove":
        phases = push_plate_phases(K)
    elif task == "put_bowl_on_plate":
        cz = T + K.u(0.13, 0.17, 0.15)
        d = np.array([K.u(-0.01, 0.01, 0.0), K.u(-0.01, 0.01, 0.0), PLATE_H])
        phases = pick_phases(K, bowl_grasp_fn(K), yaw=BOWL_YAW, lift_to=lambda o: cz) + place_phases(
            K, "bowl", lambda o: obj(o, "plate") + d, lambda o: cz, yaw=BOWL_YAW)
    elif task == "put_bowl_on_stove":
        cz = T + K.u(0.15, 0.19, 0.17)
        d = BURNER_OFF + [K.u(-0.008, 0.008, 0.0), K.u(-0.008, 0.008, 0.0), 0]
        phases = pick_phases(K, bowl_grasp_fn(K), yaw=BOWL_YAW, lift_to=lambda o: cz) + place_phases(
            K, "bowl", lambda o: o["fixtures"]["stove"] + d, lambda o: cz, yaw=BOWL_YAW)
    elif task == "put_bowl_on_top_of_cabinet":
        cz = T + CAB_H + K.u(0.08, 0.12, 0.1)
        d = [0.03 + K.u(-0.01, 0.01, 0.0), K.u(-0.012, 0.012, 0.0), CAB_H]
        phases = pick_phases(K, bowl_grasp_fn(K), yaw=BOWL_YAW, lift_to=lambda o: cz) + place_phases(
            K, "bowl", lambda o: cab_to_world(o, d), lambda o: cz, yaw=BOWL_YAW)
    elif task == "put_cream_cheese_in_bowl":
        cz = T + K.u(0.14, 0.18, 0.16)
        g = np.array([K.u(-0.01, 0.01, 0.0), K.u(-0.003, 0.003, 0.0), CHEESE_GRASP_Z + K.u(-0.004, 0.004, 0.0)])
        d = np.array([K.u(-0.008, 0.008, 0.0), K.u(-0.008, 0.008, 0.0), 0.008])
        phases = pick_phases(K, lambda o: obj(o, "cream_cheese") + g, lift_to=lambda o: cz) + place_phases(
            K, "cream_cheese", lambda o: obj(o, "bowl") + d, lambda o: cz, release_above=0.03)
    elif task == "put_wine_bottle_on_rack":
        gz = BOTTLE_GRASP_Z + K.u(-0.008, 0.008, 0.0)
        cz = T + K.u(0.15, 0.18, 0.16) + gz
        d = np.array([K.u(-0.004, 0.004, 0.0), K.u(-0.004, 0.004, 0.0), RACK_FLOOR])
        phases = pick_phases(K, lambda o: obj(o, "wine_bottle") + [0, 0, gz], lift_to=lambda o: cz) + place_phases(
            K, "wine_bottle", lambda o: o["fixtures"]["wine_rack"] + d, lambda o: cz)
    elif task == "put_wine_bottle_on_top_of_cabinet":
        gz = BOTTLE_GRASP_Z + K.u(-0.008, 0.008, 0.0)
        cz = T + CAB_H + K.u(0.04, 0.07, 0.05) + gz
        d = [0.04 + K.u(-0.01, 0.01, 0.0), K.u(-0.015, 0.015, 0.0), CAB_H]
        phases = pick_phases(K, lambda o: obj(o, "wine_bottle") + [0, 0, gz], lift_to=lambda o: cz) + place_phases(
            K, "wine_bottle", lambda o: cab_to_world(o, d), lambda o: cz)
    elif task == "open_top_drawer_put_bowl_inside":
        cz = T + CAB_H + K.u(0.05, 0.07, 0.06)
        dy = K.u(-0.008, 0.008, 0.0)
        def dest(o):
            q = o["joints"]["drawer_top_joint"]
            return cab_to_world(o, [q + 0.015, dy, DRAWER_Z0["top"] + 0.006 + 0.006])
        phases = drawer_phases(K, "top", target_q=0.195, fast=True) + pick_phases(
            K, bowl_grasp_fn(K), yaw=BOWL_YAW, lift_to=lambda o: cz, fast=True) + place_phases(
            K, "bowl", dest, lambda o: cz, yaw=BOWL_YAW, vcarry=0.7)
    else:
        raise KeyError(task)
    if rng is not None:              # per-phase speed: a person is faster or slower in each movement
        long_task = task == "open_top_drawer_put_bowl_inside"      # must finish within 300 steps
        for ph in phases:
            lo, hi = (0.85, 1.15) if ph.fine else ((0.9, 1.3) if long_task else (0.7, 1.3))
            sc = float(rng.uniform(lo, hi))
            ph.vmax = min(ph.vmax * sc, 1.0)
            ph.gain *= float(rng.uniform(lo, hi))
            if ph.steps is not None and not ph.fine:
                ph.steps = max(1, int(round(ph.steps * float(rng.uniform(0.6, 1.5)))))
    return phases


def disengage_phases(obs, gripper_command):
    """Before a new script starts mid-episode (a switch): let go of what the fingers hold and back off
    upward, keeping the hand's orientation.  Without it the next script starts from wherever the last
    one was: its first phase closes the gripper (drawer, stove, push scripts), re-grasping e.g. a bowl
    just set on the plate and carrying it along into the knob, or it moves straight off with the fingers
    still hooked behind a drawer handle.  holding = closed command on something (pads > 5 mm apart)."""
    holding = gripper_command > 0 and obs["gripper_opening_m"] > 0.005
    grip = OPEN if holding or gripper_command <= 0 else CLOSE
    def rot(o, s):
        return anchored(s, "R", lambda: quat2mat(o["eef_quat"]))
    def up(o, s):
        p = anchored(s, "p", lambda: o["eef_pos"].copy())
        return np.array([p[0], p[1], max(p[2] + 0.03, TABLE_Z + 0.2)])
    phases = [Phase(lambda o, s: (anchored(s, "p", lambda: o["eef_pos"].copy()), rot(o, s), OPEN), steps=8)] \
        if holding else []
    return phases + [Phase(lambda o, s: (up(o, s), rot(o, s), grip), tol=0.015, max_steps=30)]


def action(task_name, obs_dict, state_dict):
    """state_dict["switched"] = the gripper command (-1..1) when the script starts after a mid-episode
    switch: the script then first disengages (disengage_phases)."""
    if "phases" not in state_dict:
        state_dict["phases"] = build(task_name, state_dict.get("rng"))
        if "switched" in state_dict:
            state_dict["phases"] = disengage_phases(obs_dict, state_dict["switched"]) + state_dict["phases"]
    return run_phases(state_dict["phases"], obs_dict, state_dict)
