r"""Robot bridge: one DROID robot on the bus in the sim daemon's place (docs/deploy.md).

    .venv/bin/python tools/robot_bridge.py --backend fake --instruction "close the oven" &   # dry run
    python tools/robot_bridge.py --backend droid --lcm-url 'udpm://239.255.76.67:7667?ttl=1' \
        --cameras exterior_1_left=24259877,wrist=13062452 --instruction "close the oven"

Publishes observation_t (env 0) and JPEG image_t frames (RESTEER_IMAGE_<NAME>) like the sim, and
executes action_chunk_t JOINT_VELOCITY chunks (8 values: 7 joint velocities in [-1, 1] x 0.2 rad per
step, gripper position 0 open .. 1 closed) at DROID's 15 Hz through RobotEnv(action_space=
"joint_velocity", gripper_action_space="position").step(). Lock-step protocol as the sim's: a chunk
must answer the current episode, step and instruction with an empty queue; its first n_execute
actions are queued; an instruction switch drops the queue. Steps count executed actions; while the
queue is empty the arm holds (zero joint velocity, gripper kept) and waits for the next chunk.

Safety (class Safety, pure): chunks with NaN/inf, a wrong shape, values outside [-1, 1] or the wrong
action space are refused (one stderr line + REJECTED_INPUT); joint speeds above --max-joint-vel-rad-s
are scaled down (direction kept, one stderr line per chunk); an action whose predicted end-effector
position (measured + FK(q + dq) - FK(q), Franka Panda kinematics) leaves the --workspace-m box, or
that drives a joint further past its limit, is replaced by a hold (REJECTED_INPUT once per run of
refusals); after --watchdog-s without an executed action one STALL event is published.
--auth-key FILE (tools/auth.py, docs/deploy.md "Threat model and authentication"): everything the
bridge publishes is signed (on RESTEER_SIGNED_<X>), and only signed, fresh, non-replayed
ACTION / INSTRUCTION / SIM_CMD messages are accepted; plain, replayed or badly signed ones are
refused and counted (stderr, sim_info_t.rejected_messages, the exit summary).
--backend fake is a kinematic stand-in (q += dq exactly, no physics, synthetic grey frames).
"""
from __future__ import annotations

import collections
import io
import math
import sys
import time
from dataclasses import dataclass

import numpy as np

import cli
from cli import UserError
from openpi_backend import MAX_OPENING_M
from panda import PANDA_Q_MAX_RAD, PANDA_Q_MIN_RAD, RESET_JOINTS_RAD, panda_fk, quat_wxyz
from resteer import (action_chunk_t, event_t, image_t, instruction_t, observation_t, physics_state_t,
                     sim_command_t, sim_info_t)
from simbus import ACTION, EVENT, IMAGE_PREFIX, INSTRUCTION, OBS, SIM_CMD, SIM_INFO, Bus, now_us
from auth import open_bus

CONTROL_HZ = 15                   # DROID's control rate
JOINT_DELTA_PER_STEP_RAD = 0.2    # action 1.0 = 0.2 rad per step (DROID's max_joint_delta)
ACTION_DIM = 8                    # 7 joint velocities + gripper position
JOINT_MARGIN_RAD = 0.05           # refuse motion within this of a joint limit (further outward)
# the paper's four real-world tasks (droid_kitchen)
DEFAULT_TASKS = ["close the oven", "put the tea bag in the drawer", "put the white bowl on the shelf",
                 "put the white bowl in the sink"]

MAX_PENDING = 32   # scheduled instructions kept at once (as the sim daemon)


@dataclass
class Args:
    backend: str = "fake"          # droid (a real robot through DROID's RobotEnv) | fake (kinematic stand-in, no physics)
    lcm_url: str = ""              # LCM provider ("" = LCM default, udpm ttl=0: this host only); robot LAN: udpm://239.255.76.67:7667?ttl=1
    sim_id: str = "droid"          # our id on the bus (observations, events, sim info)
    scene: str = "droid_real"      # scene name stamped on observations and sim info
    tasks: str = ";".join(DEFAULT_TASKS)  # known instructions, ';'-separated ("*" = accept any instruction)
    instruction: str = ""          # start an episode at once with this instruction ("" = wait for a RESET command)
    step_limit: int = 600          # steps per episode started by --instruction (600 = 40 s at 15 Hz)
    cameras: str = ""              # NAME=SERIAL,...: DROID camera SERIAL's left image on RESTEER_IMAGE_<NAME>
    image_size: int = 224          # frames resized with padding to N x N before JPEG (0 = native size)
    jpeg_quality: int = 90         # JPEG quality of published frames (1-95)
    max_joint_vel_rad_s: str = "1.0"   # joint speed limit, rad/s: one value or 7 comma-separated (1.0 rad/s = action 0.33)
    workspace_m: str = "0.2,-0.5,0.1,0.8,0.5,0.8"  # end-effector box xmin,ymin,zmin,xmax,ymax,zmax, m, robot base frame
    tool_offset_m: float = 0.1034  # FK tool point: this far along the flange z axis, m
    watchdog_s: float = 0.5        # no executed action for this long: one STALL event (the arm already holds)
    republish_s: float = 1.0       # re-publish the waiting observation this often (a restarted policy answers it)
    binarize_gripper: bool = True  # gripper target > 0.5 -> 1 (closed) else 0, as openpi's DROID example does
    run_s: float = 0.0             # exit after this many seconds (0 = until killed or SHUTDOWN)
    verbose: bool = False          # print stale (late) chunks on stderr
    auth_key: str = ""             # shared key file (chmod 600): sign what we publish, accept only signed actions, instructions and commands ("" = no authentication; docs/deploy.md)

    def check(self) -> None:
        settings(self)


def euler_xyz_matrix(rpy) -> np.ndarray:
    """DROID's cartesian_position angles (scipy "xyz", extrinsic): R = Rz(yaw) Ry(pitch) Rx(roll)."""
    (cr, sr), (cp, sp), (cy, sy) = [(math.cos(a), math.sin(a)) for a in rpy]
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], [-sp, cp * sr, cp * cr]])


def _dist_outside(p, lo, hi) -> float:
    return float(np.linalg.norm(np.maximum(lo - p, 0) + np.maximum(p - hi, 0)))


class Safety:
    """The bridge's safety logic, pure (no bus, no robot; times are passed in). command() turns one
    queued action (or None: nothing queued) into the 8 values to send, plus notes [(kind, message)]:
    clip (speed scaled down), workspace / joint_limit (refused: arm held), stall (watchdog), resume."""

    def __init__(self, max_joint_vel_rad_s, box_lo_m, box_hi_m, watchdog_s: float, tool_offset_m: float,
                 binarize_gripper: bool = True):
        self.vmax = np.broadcast_to(np.asarray(max_joint_vel_rad_s, float), (7,)).copy()
        self.lo, self.hi = np.asarray(box_lo_m, float), np.asarray(box_hi_m, float)
        self.watchdog_s, self.tool, self.binarize = watchdog_s, tool_offset_m, binarize_gripper
        self.reset(0.0, 0.0)

    def reset(self, now: float, gripper: float) -> None:
        """New episode: hold the measured gripper; the watchdog counts from now."""
        self.gripper_cmd, self.last_action_t, self.stalled = float(gripper), now, False

    @staticmethod
    def check_chunk(c) -> str | None:
        """Why chunk c must be refused (wrong space, shape, n_execute, NaN/inf, range), or None."""
        if c.action_space != action_chunk_t.JOINT_VELOCITY:
            return f"action_space {c.action_space} is not JOINT_VELOCITY (1), the space of this robot"
        if c.dim != ACTION_DIM or c.horizon < 1 or len(c.actions) != c.horizon or \
                any(len(row) != ACTION_DIM for row in c.actions):
            return f"chunk must be horizon x {ACTION_DIM}, got {c.horizon} x {c.dim} ({len(c.actions)} rows)"
        if not 1 <= c.n_execute <= c.horizon:
            return f"n_execute {c.n_execute} outside [1, {c.horizon}]"
        a = np.asarray(c.actions, dtype=np.float64)
        bad = np.argwhere(~np.isfinite(a) | (np.abs(a) > 1))
        if len(bad):
            i, k = bad[0]
            return f"action {i}[{k}] = {a[i, k]} is not finite or outside [-1, 1]"
        return None

    def command(self, action, q, eef_pos, now: float):
        """(8 values for RobotEnv.step, notes). action None or refused -> hold: zero velocity, gripper kept."""
        notes = []
        if action is None:
            if not self.stalled and now - self.last_action_t >= self.watchdog_s:
                self.stalled = True
                notes.append(("stall", f"no action for {now - self.last_action_t:.2f} s: holding the arm"))
            return np.r_[np.zeros(7), self.gripper_cmd], notes
        if self.stalled:
            notes.append(("resume", f"actions again after {now - self.last_action_t:.2f} s"))
        self.last_action_t, self.stalled = now, False
        a = np.asarray(action, dtype=np.float64)
        g = min(max(a[7], 0.0), 1.0)
        self.gripper_cmd = (1.0 if g > 0.5 else 0.0) if self.binarize else g
        v = a[:7].copy()
        speed = np.abs(v) * JOINT_DELTA_PER_STEP_RAD * CONTROL_HZ   # rad/s
        scale = float(np.min(np.where(speed > self.vmax, self.vmax / np.maximum(speed, 1e-12), 1.0)))
        if scale < 1:
            j = int(np.argmax(speed / self.vmax))
            notes.append(("clip", f"joint {j + 1} at {speed[j]:.2f} rad/s > {self.vmax[j]:.2f}: "
                                  f"velocities scaled by {scale:.3f}"))
            v *= scale
        q = np.asarray(q, float)
        q_next = q + v * JOINT_DELTA_PER_STEP_RAD
        past = lambda x: np.maximum(PANDA_Q_MIN_RAD + JOINT_MARGIN_RAD - x, 0) + \
            np.maximum(x - PANDA_Q_MAX_RAD + JOINT_MARGIN_RAD, 0)
        worse = (past(q_next) > 0) & (past(q_next) >= past(q))
        if worse.any():
            j = int(np.argmax(worse))
            notes.append(("joint_limit", f"joint {j + 1} would go to {q_next[j]:.3f} rad, past its limit "
                                         f"[{PANDA_Q_MIN_RAD[j]}, {PANDA_Q_MAX_RAD[j]}] - {JOINT_MARGIN_RAD}"))
            return np.r_[np.zeros(7), self.gripper_cmd], notes
        eef = np.asarray(eef_pos, float)
        pred = eef + panda_fk(q_next, self.tool)[:3, 3] - panda_fk(q, self.tool)[:3, 3]
        d_pred = _dist_outside(pred, self.lo, self.hi)
        if d_pred > 0 and d_pred >= _dist_outside(eef, self.lo, self.hi):
            notes.append(("workspace", f"end effector would go to {np.round(pred, 3).tolist()} m, outside the "
                                       f"workspace {self.lo.tolist()}..{self.hi.tolist()}"))
            return np.r_[np.zeros(7), self.gripper_cmd], notes
        return np.r_[v, self.gripper_cmd], notes


class FakeRobot:
    """Kinematic stand-in, NOT physics: q += v x 0.2 rad exactly, the gripper jumps to its target,
    Panda FK for the end effector, grey synthetic frames for each camera name."""

    def __init__(self, cameras: dict, tool_offset_m: float):
        self.cameras, self.tool = list(cameras), tool_offset_m
        self.reset()

    def reset(self) -> None:
        self.q, self.qd, self.g = RESET_JOINTS_RAD.copy(), np.zeros(7), 0.0

    def step(self, a) -> None:
        self.qd = np.asarray(a[:7], float) * JOINT_DELTA_PER_STEP_RAD * CONTROL_HZ
        self.q = self.q + np.asarray(a[:7], float) * JOINT_DELTA_PER_STEP_RAD
        self.g = float(a[7])

    def observe(self) -> dict:
        T = panda_fk(self.q, self.tool)
        return {"q": self.q.copy(), "qd": self.qd.copy(), "gripper": self.g, "eef_pos": T[:3, 3],
                "eef_quat": quat_wxyz(T[:3, :3]), "images": {n: np.full((180, 320, 3), 128, np.uint8)
                                                             for n in self.cameras}}


class DroidRobot:
    """DROID's RobotEnv (the robot's control laptop; constructing it moves the arm to its reset joints)."""

    def __init__(self, cameras: dict):
        try:
            from droid.robot_env import RobotEnv
        except ImportError as e:
            raise UserError(f"the droid package is not installed ({e}); run this on the robot's control "
                            "laptop in DROID's Python environment, or use --backend fake") from None
        self.cameras = cameras
        self.env = RobotEnv(action_space="joint_velocity", gripper_action_space="position")

    def reset(self) -> None:
        self.env.reset()

    def step(self, a) -> None:
        self.env.step(np.asarray(a, dtype=np.float64))

    def observe(self) -> dict:
        o = self.env.get_observation()
        rs, frames, images = o["robot_state"], o.get("image", {}), {}
        for name, serial in self.cameras.items():
            key = next((k for k in frames if serial in k and "left" in k), None)
            if key is None:
                raise UserError(f"no left image of camera {serial} in RobotEnv's images {sorted(frames)} (--cameras)")
            images[name] = np.ascontiguousarray(np.asarray(frames[key])[..., :3][..., ::-1])  # BGR(A) -> RGB
        pose = np.asarray(rs["cartesian_position"], float)
        return {"q": np.asarray(rs["joint_positions"], float), "qd": np.asarray(rs["joint_velocities"], float),
                "gripper": float(rs["gripper_position"]), "eef_pos": pose[:3],
                "eef_quat": quat_wxyz(euler_xyz_matrix(pose[3:6])), "images": images}


class Bridge:
    """The sim daemon's protocol for one robot (env 0): episodes, chunks, switches, events, sim info."""

    def __init__(self, args: Args, bus: Bus, robot, safety: Safety, tasks: list):
        self.args, self.bus, self.robot, self.safety, self.tasks = args, bus, robot, safety, tasks
        self.status, self.episode, self.step, self.step_limit = sim_info_t.ENV_IDLE, -1, 0, args.step_limit
        self.instruction, self.instruction_step, self.pending = "", 0, []   # pending: [(step, text)]
        self.queue, self.moving, self.last_action = collections.deque(), False, np.zeros(7)
        self.m, self.waiting_since, self.refusing, self.clip_said, self.shutdown = None, 0.0, False, False, False
        self.n_steps = self.n_rejected = self.n_stale = self.n_clipped = 0

    # -- messages out
    def say(self, msg: str) -> None:
        print(f"{self.args.sim_id}: {msg}", file=sys.stderr)

    def event(self, type_: int, msg: str, request_id: int = -1, end_reason: int = 0) -> None:
        e = event_t()
        e.utime, e.sim_id, e.env_id, e.episode_id, e.request_id = now_us(), self.args.sim_id, 0, self.episode, request_id
        e.type, e.step, e.message, e.end_reason, e.instruction = type_, self.step, msg, end_reason, self.instruction
        e.success, e.success_step, e.n_tasks, e.first_success_step = False, -1, len(self.tasks), [-1] * len(self.tasks)
        self.bus.publish(EVENT, e)

    def reject(self, ch: str, why: str, request_id: int = -1) -> None:
        self.n_rejected += 1
        self.say(f"rejected {ch}: {why}")
        self.event(event_t.REJECTED_INPUT, f"{ch}: {why}", request_id)

    def n_auth_refused(self) -> int:
        """Messages refused by --auth-key (unsigned, bad MAC, replayed, stale, malformed); 0 without a key."""
        v = getattr(self.bus, "verifier", None)
        return v.refused if v is not None else 0

    def publish_info(self) -> None:
        s = sim_info_t()
        s.utime, s.sim_id, s.version, s.scene = now_us(), self.args.sim_id, "robot_bridge 1", self.args.scene
        s.mode, s.control_hz, s.substeps, s.timestep_s = sim_info_t.LOCKSTEP, CONTROL_HZ, 0, 0.0
        s.action_space, s.n_tasks = action_chunk_t.JOINT_VELOCITY, len(self.tasks)
        s.task_names = ["_".join(t.split()) for t in self.tasks]   # e.g. close_the_oven
        s.task_instructions, s.n_objects, s.object_names, s.n_fixture_joints = list(self.tasks), 0, [], 0
        s.fixture_joint_names, s.n_cameras = [], len(self.robot.cameras)
        s.camera_names, s.nq = list(self.robot.cameras), 0
        s.nv = s.nu = s.na = s.nmocap = 0
        s.n_envs, s.env_status, s.env_episode_id, s.env_step = 1, [self.status], [self.episode], [self.step]
        s.control_steps_total, s.rejected_messages = self.n_steps, self.n_rejected + self.n_stale + self.n_auth_refused()
        self.bus.publish(SIM_INFO, s)

    def publish_obs(self, over: bool = False) -> None:
        m, o = self.m, observation_t()
        o.utime, o.sim_id, o.env_id, o.episode_id, o.scene = now_us(), self.args.sim_id, 0, self.episode, self.args.scene
        o.layout_seed, o.step, o.step_limit, o.episode_over = -1, self.step, self.step_limit, over
        o.instruction, o.instruction_step, o.queued_actions = self.instruction, self.instruction_step, len(self.queue)
        o.task_index = self.tasks.index(self.instruction) if self.instruction in self.tasks else -1
        o.last_action = self.last_action.tolist()          # the 7 joint velocities (the gripper: gripper_command)
        o.n_joints, o.joint_pos, o.joint_vel = 7, m["q"].tolist(), m["qd"].tolist()
        o.gripper_opening_m = (1 - m["gripper"]) * MAX_OPENING_M   # openpi_backend's gripper_position inverts this
        o.gripper_command = 2 * self.safety.gripper_cmd - 1
        o.eef_pos, o.eef_quat = list(map(float, m["eef_pos"])), list(map(float, m["eef_quat"]))
        o.n_objects, o.object_names, o.object_pose, o.n_fixtures, o.fixture_names, o.fixture_pose = 0, [], [], 0, [], []
        o.n_fixture_joints, o.fixture_joint_names, o.fixture_joint_pos = 0, [], []
        o.n_tasks, o.task_success, o.first_success_step = len(self.tasks), [False] * len(self.tasks), [-1] * len(self.tasks)
        o.state = physics_state_t()
        self.bus.publish(OBS, o)
        for name, rgb in m["images"].items():   # after the observation of the same step, as the sim
            self.bus.publish(IMAGE_PREFIX + name.upper(), self.frame(name, rgb))
        self.waiting_since = time.monotonic()

    def frame(self, name: str, rgb) -> image_t:
        from PIL import Image
        if self.args.image_size > 0:
            from openpi_client import image_tools
            rgb = image_tools.resize_with_pad(rgb, self.args.image_size, self.args.image_size)
        buf = io.BytesIO()
        Image.fromarray(np.asarray(rgb, np.uint8)).save(buf, format="JPEG", quality=self.args.jpeg_quality)
        img = image_t()
        img.utime, img.sim_id, img.env_id, img.episode_id, img.step = now_us(), self.args.sim_id, 0, self.episode, self.step
        img.camera, img.height, img.width = name, rgb.shape[0], rgb.shape[1]
        img.encoding, img.data = image_t.JPEG, buf.getvalue()
        img.size = len(img.data)
        return img

    # -- episodes
    def start(self, instruction: str, episode_id: int, step_limit: int, request_id: int = -1, home: bool = False):
        self.end(event_t.END_CLOSED)
        if home:
            self.robot.reset()   # DROID: a blocking move to the reset joints, gripper opened
        self.m = self.robot.observe()
        self.status, self.episode, self.step, self.step_limit = sim_info_t.ENV_RUNNING, episode_id, 0, step_limit
        self.instruction, self.instruction_step, self.pending = instruction, 0, []
        self.queue.clear()
        self.moving, self.refusing, self.last_action = False, False, np.zeros(7)
        self.safety.reset(time.monotonic(), self.m["gripper"])
        self.event(event_t.EPISODE_START, f"episode {episode_id}: '{instruction}'", request_id)
        self.publish_obs()

    def end(self, reason: int) -> None:
        if self.status != sim_info_t.ENV_RUNNING:
            return
        self.status, self.moving = sim_info_t.ENV_DONE, False
        self.queue.clear()
        self.hold()
        self.event(event_t.EPISODE_END, f"episode {self.episode} ended at step {self.step}", end_reason=reason)

    def hold(self) -> None:
        try:
            self.robot.step(np.r_[np.zeros(7), self.safety.gripper_cmd])
        except Exception as e:  # the robot may be what failed
            self.say(f"error: cannot hold the arm: {type(e).__name__}: {e}")

    def switch(self, text: str) -> None:
        self.instruction, self.instruction_step = text, self.step
        self.queue.clear()
        self.event(event_t.INSTRUCTION_APPLIED, f"instruction now '{text}'")

    # -- messages in
    def valid_text(self, text: str) -> str | None:
        if self.tasks and text not in self.tasks:
            return f"unknown instruction '{text}' (known: {'; '.join(self.tasks)})"
        return None if text else "empty instruction"

    def on_action(self, ch, c) -> None:
        if c.sim_id != self.args.sim_id:
            return
        why = "unknown env {c.env_id} (this robot is env 0)".format(c=c) if c.env_id != 0 else Safety.check_chunk(c)
        if why is None and c.episode_id == self.episode and c.obs_step > self.step:
            why = f"chunk answers step {c.obs_step} but the robot is at step {self.step}"
        if why:
            return self.reject(ch, why)
        if self.status != sim_info_t.ENV_RUNNING or c.episode_id != self.episode or c.obs_step != self.step \
                or c.instruction != self.instruction or self.queue or self.moving:
            self.n_stale += 1   # late (old step, episode or instruction): dropped quietly
            if self.args.verbose:
                self.say(f"stale chunk (episode {c.episode_id} step {c.obs_step} '{c.instruction}')")
            return
        self.queue.extend(np.asarray(c.actions[:c.n_execute], dtype=np.float64))
        self.clip_said = False

    def on_instruction(self, ch, m) -> None:
        if m.sim_id and m.sim_id != self.args.sim_id:
            return
        why = self.valid_text(m.text)
        if why is None:
            if m.env_id not in (-1, 0):
                why = f"unknown env {m.env_id} (this robot is env 0)"
            elif m.apply_at_step < -1:
                why = f"apply_at_step must be >= -1, got {m.apply_at_step}"
            elif self.status != sim_info_t.ENV_RUNNING:
                why = "no running episode"
            elif m.episode_id not in (-1, self.episode):
                why = f"episode {m.episode_id} is not running"
            elif 0 <= m.apply_at_step < self.step:
                why = f"apply_at_step {m.apply_at_step} already passed (robot at step {self.step})"
            elif len(self.pending) >= MAX_PENDING:
                why = f"already {MAX_PENDING} instructions pending"
        if why:
            return self.reject(ch, why)
        if m.apply_at_step > self.step or self.moving:   # an action in flight: its step comes first
            self.pending.append((max(m.apply_at_step, self.step + 1), m.text))   # at the next step boundary
            return
        self.switch(m.text)
        self.publish_obs()   # this step again, under the new instruction, with an empty queue

    def on_command(self, ch, c) -> None:
        if c.sim_id != self.args.sim_id and not (c.command == sim_command_t.SHUTDOWN and c.sim_id == ""):
            return
        if c.command == sim_command_t.SHUTDOWN:
            self.shutdown = True
        elif c.command == sim_command_t.CLOSE:
            self.end(event_t.END_CLOSED)
            self.event(event_t.CLOSED, "closed", c.request_id)
        elif c.command != sim_command_t.RESET:
            self.reject(ch, f"command {c.command} not supported by a real robot (RESET, CLOSE, SHUTDOWN)", c.request_id)
        elif (why := self.valid_text(c.instruction) or (c.env_id != 0 and f"unknown env {c.env_id}") or
              (c.scene not in ("", self.args.scene) and f"scene '{c.scene}' is not '{self.args.scene}'") or
              (c.step_limit <= 0 and f"step_limit must be > 0, got {c.step_limit}")):
            self.reject(ch, why, c.request_id)
        else:
            self.start(c.instruction, c.episode_id, c.step_limit, c.request_id, home=True)

    # -- the control loop
    def tick(self, now: float) -> None:
        """One control period: observe the step just executed, then execute the next queued action or hold."""
        if self.status != sim_info_t.ENV_RUNNING:
            return
        if self.moving:   # the previous action has had one period to act: that is the new step
            self.m, self.moving = self.robot.observe(), False
            self.step += 1
            self.n_steps += 1
            for k, text in [p for p in self.pending if p[0] <= self.step]:
                self.pending.remove((k, text))
                self.switch(text)
            over = self.step >= self.step_limit
            self.publish_obs(over)
            if over:
                return self.end(event_t.END_STEP_LIMIT)
        action = self.queue.popleft() if self.queue else None
        cmd, notes = self.safety.command(action, self.m["q"], self.m["eef_pos"], now)
        self.robot.step(cmd)
        if action is not None:
            self.moving, self.last_action = True, cmd[:7]
        elif now - self.waiting_since >= self.args.republish_s:
            self.m = self.robot.observe()
            self.publish_obs()
        refused = False
        for kind, msg in notes:
            if kind in ("workspace", "joint_limit"):
                refused = True
                if not self.refusing:   # once per run of refusals, not every step
                    self.reject(ACTION, f"step {self.step}: {msg}; holding")
            elif kind == "stall":
                self.say(msg)
                self.event(event_t.STALL, f"env 0: {msg}")
            elif kind == "clip":
                self.n_clipped += 1
                if not self.clip_said:   # once per chunk
                    self.clip_said = True
                    self.say(f"step {self.step}: {msg}")
            elif kind == "resume":
                self.say(msg)
        self.refusing = refused if action is not None else self.refusing


def parse_floats(text: str, n: tuple, what: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        v = np.array([])
    if len(v) not in n or not np.isfinite(v).all():
        raise UserError(f"--{what}: want {' or '.join(map(str, n))} comma-separated numbers, got '{text}'")
    return v


def settings(args: Args):
    """(tasks, speed limits, workspace box, cameras) of the command line; UserError if bad."""
    tasks = [] if args.tasks.strip() == "*" else [t.strip() for t in args.tasks.split(";") if t.strip()]
    vmax = parse_floats(args.max_joint_vel_rad_s, (1, 7), "max-joint-vel-rad-s")
    box = parse_floats(args.workspace_m, (6,), "workspace-m")
    if (vmax <= 0).any() or (box[:3] >= box[3:]).any() or not args.watchdog_s > 0:
        raise UserError("speed limits and --watchdog-s must be > 0, and the workspace min < max on each axis")
    if args.step_limit <= 0 or args.image_size < 0 or not 1 <= args.jpeg_quality <= 100:
        raise UserError("--step-limit must be > 0, --image-size >= 0 and --jpeg-quality in [1, 100]")
    cli.in_range("--image-size", args.image_size, 0, 4096)
    cli.positive("--republish-s", args.republish_s)
    cli.nonneg("--run-s", args.run_s)
    cli.in_range("--tool-offset-m", args.tool_offset_m, -1.0, 1.0)
    cli.choice("--backend", args.backend, ("droid", "fake"))
    if not args.sim_id:
        raise UserError("--sim-id must not be empty")
    try:
        cameras = dict(kv.split("=", 1) if "=" in kv else (kv, kv) for kv in args.cameras.split(",") if kv)
    except ValueError:
        raise UserError(f"--cameras: want NAME=SERIAL,..., got '{args.cameras}'") from None
    if args.instruction and tasks and args.instruction not in tasks:
        raise UserError(f"unknown instruction '{args.instruction}' (known: {'; '.join(tasks)}; --tasks)")
    if getattr(args, "auth_key", ""):
        cli.in_file("--auth-key", args.auth_key)
    return tasks, vmax, box, cameras


def main(args: Args) -> int:
    tasks, vmax, box, cameras = settings(args)
    bus = open_bus(args.lcm_url, args.auth_key, args.sim_id)   # before the robot: a bad key must not move the arm
    if args.backend == "fake":
        robot = FakeRobot(cameras, args.tool_offset_m)
    elif args.backend == "droid":
        robot = DroidRobot(cameras)
    else:
        raise UserError(f"unknown backend '{args.backend}' (droid, fake)")
    safety = Safety(vmax, box[:3], box[3:], args.watchdog_s, args.tool_offset_m, args.binarize_gripper)
    br = Bridge(args, bus, robot, safety, tasks)
    bus.subscribe(ACTION, action_chunk_t, br.on_action)
    bus.subscribe(INSTRUCTION, instruction_t, br.on_instruction)
    bus.subscribe(SIM_CMD, sim_command_t, br.on_command)
    br.say(f"{args.backend} robot on the bus as '{args.sim_id}', {CONTROL_HZ} Hz, tasks: {'; '.join(tasks) or 'any'}"
           + (f"; signed messages only (key id {bus.verifier.key_id})" if args.auth_key else ""))
    period_s, next_tick, next_info = 1.0 / CONTROL_HZ, time.monotonic(), 0.0
    t_end = time.monotonic() + args.run_s if args.run_s > 0 else math.inf
    try:
        br.publish_info()
        if args.instruction:
            br.start(args.instruction, int(time.time()), args.step_limit)   # episode id: unique per start
        while not br.shutdown and time.monotonic() < t_end:
            now = time.monotonic()
            if now >= next_info:
                br.publish_info()
                next_info = now + 1.0
            try:
                if now < next_tick:
                    bus.handle(min(next_tick, next_info) - now)
                    continue
                next_tick = max(next_tick + period_s, now)   # late ticks are not made up in a burst
                br.tick(now)
            except Exception as e:  # the robot failed (DROID raises many types): report, end the episode
                br.say(f"error: robot: {type(e).__name__}: {e}")
                br.event(event_t.ERROR, f"robot: {type(e).__name__}: {e}")
                br.end(event_t.END_ERROR)
    finally:
        br.end(event_t.END_CLOSED)
        br.say(f"{br.n_steps} steps, {br.n_clipped} speed-limited actions, {br.n_rejected} rejected and "
               f"{br.n_stale} stale messages" + (f"; auth: {bus.verifier.summary()}" if args.auth_key else ""))
    return 0


if __name__ == "__main__":
    import signal

    from cli import run

    def _stop(signum, frame):   # SIGTERM like ^C: the finally block holds the arm
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, _stop)
    run(main, Args, __doc__)
