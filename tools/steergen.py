r"""SteerGen: stage-aware bridges from states of task A to matched states of task B, run in the sim.

    .venv/bin/python tools/steergen.py --demos data/demos.rsd.zst --out data/steergen          # step-matched
    .venv/bin/python tools/steergen.py --demos data/demos.rsd.zst --mode stage_matched --follow-target \
        --select cmi --tuples results/cmi/low_cmi.json --out data/steergen_stage
    .venv/bin/python tools/dataset.py data/steergen/steergen.rsd.zst
    # on a cluster: N shards (same flags plus --shard I/N, each its own --out), then join them
    .venv/bin/python tools/steergen.py --demos data/demos.rsd.zst --shard 0/2 --out data/steergen.0   # and 1/2 -> .1
    .venv/bin/python tools/steergen.py --demos data/demos.rsd.zst --merge-shards data/steergen.0,data/steergen.1 \
        --out data/steergen

Plans bridges between demo states, restores A's physics state in the sim with B's instruction
(SET_STATE at A's step), tracks the waypoints closed-loop from the measured pose (one action per
step: (target - measured) / 0.05 m and axis-angle(R_target R_measured^T) / 0.5 rad, clipped to
[-1, 1]; the target advances one waypoint per step, skipping waypoints already within 5 mm / 0.05;
then up to --settle-steps at the last one), and CLOSEs the episode. Kept bridges are logged
(<out>/logs/<id>.lcmlog.zst: SIM_INFO, the SET_STATE command, the env's observations, actions and
events); the selected ones become <out>/steergen.rsd.zst (source "steergen"), every frame labelled
with B's instruction. <out>/manifest.json holds the config and every bridge; re-running the same
command skips finished bridges (bridge i of the plan, or of a --shard's part of it, always runs in env
i % n_envs, so a resumed run gives the same manifest and dataset bytes). stdout: a per-pair table, the
dataset path.

--shard I/N runs only bridges I, I + N, I + 2N, ... of the plan (tools/shards.py) into its own --out, a
normal resumable directory whose manifest records the shard (a re-run into another shard's or an
unsharded directory is refused); a shard writes no dataset (the selection is over all bridges).
--merge-shards D0,D1,... (the N shard directories, any order, with the same flags otherwise) checks that
they are the N complete shards of this run, copies their bridge records and logs into --out and writes
the manifest and dataset the unsharded run gives, byte for byte (with the same --sim-id, recorded in the
dataset; no sim is needed). The merged --out is an ordinary unsharded output directory.

--cameras agentview,wrist (--camera-size 128..256, default 224) starts the private sim publishing those cameras
at every control step, keeps each bridge's frames (RESTEER_IMAGE_<CAMERA>) in its log and writes the
dataset with them (log_to_dataset.py --images); with --lcm-url the sim must have been started with them.

- step_matched: demo j of A and demo j of B (j < --demo-pairs) at the same step k (--steps);
  gripper as B's first command (--gripper target): closed (+1) into the tasks that push, press or
  pull with closed fingers (drawers, plate, stove), open (-1) into the pick tasks. --gripper open
  keeps it open always (the bridges before 2026-12-13: into the stove they taught "open fingers,
  creep toward the knob", which the stove demos never do).
- stage_matched: the source is the first frame of A's carry segment, a target is one of
  <= --max-candidates frames (evenly spread) of B's carry segments, chosen by argmin
  dist_to_go_m + |eef_B - eef_A|; pairs only where A and B carry the same object
  (OBJECT_OF_TASK: bowl 1, 3, 4, 5; cream cheese 6; bottle 7, 8); gripper closed (+1), first
  --close-steps steps holding still so the fingers close on the object.
- carry segment = the first run of closing actions whose pads are > --grasp-opening-m apart 8
  frames in (an object between the fingers). For tasks 3-8 this is the dataset's stage 1; for task 1
  the dataset's stage 1 is the drawer pull (closed empty fingers) and the bowl carry is labelled 2.
- waypoints: straight line in position, SLERP in orientation, evenly in t, as few as keep
  neighbours <= --max-pos-m apart and <= --max-quat apart in quaternion distance
  d(q1, q2) = min(|q1 - q2|, |q1 + q2|) = 2 sin(angle / 4) (~ angle / 2; 0.05 ~ 0.1 rad), both ends
  included (0.1 m -> 21, 0.5 rad -> 6, no motion -> 2).
- 7-D pose error = sqrt(|p - p_B|^2 + d(q, q_B)^2) (m and quaternion units). Kept if <= --keep-err,
  at least one step was executed (step 0 of step-matched demos is the same home pose: nothing to
  learn), for stage_matched the object is still held (pads apart, moved < --max-drift-m relative to
  the gripper), and with --follow-target B's expert (tools/expert.py, same episode) then made B's
  predicate hold within --follow-steps.
- selection (of kept bridges): cmi = source step within --window of a low-CMI tuple (source A,
  target B, step), using the --max-tuples lowest-CMI tuples; random = --random-keep (default: the
  cmi count) drawn with --seed; all.
"""
from __future__ import annotations

import blas_pin  # noqa: F401  (first: the same OpenBLAS kernels on every CPU)
import hashlib
import json
import sys
import time
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

import dataset
import lcmlog
import log_to_dataset
import cli
import procs
import shards
from cli import UserError
from bridge_plan import OBJECT_OF_TASK, parse_pairs, plan, pose_err, quat_dist, select, track_action, waypoints
from expert import Expert
from simbus import ACTION, EVENT, OBS, SIM_CMD, SIM_INFO, Bus, SimClient, decode, now_us

from resteer import action_chunk_t, event_t, observation_t, physics_state_t, sim_command_t

FORMAT_VERSION = 1
# the object each task carries (per task, from the scripts in tools/waypoints.py); 0, 2, 9 carry none
RUNTIME = ("pairs", "select", "tuples", "max_tuples", "window", "random_keep", "seed", "limit", "envs", "threads",
           "lcm_url", "sim_id", "timeout_s", "save_every_s", "merge_shards")  # may change between resumed runs


@dataclass
class Args:
    demos: str = "data/demos.rsd.zst"  # demo dataset (tools/log_to_dataset.py)
    out: str = "data/steergen"         # output dir: manifest.json, logs/, steergen.rsd.zst
    mode: str = "step_matched"         # step_matched or stage_matched
    pairs: str = "all"                 # "all" or a comma list of A-B task ids, e.g. "3-4,4-3"
    steps: str = "0:50"                # step_matched: steps, start:stop[:stride] or a comma list
    demo_pairs: int = 1                # step_matched: demo j of A -> demo j of B for j < this
    gripper: str = "target"            # step_matched bridge gripper: target (B's first command) or open (always)
    max_candidates: int = 50           # stage_matched: candidate target frames per (source, B)
    grasp_opening_m: float = 0.003     # a closed run is a grasp if the pads stay this far apart
    follow_target: bool = False        # after a kept bridge run B's expert; keep only if B succeeds
    follow_steps: int = 300            # step limit of that continuation
    max_pos_m: float = 0.005           # waypoint spacing, position (m)
    max_quat: float = 0.05             # waypoint spacing, quaternion distance |q1 - q2| (sign-aligned)
    settle_steps: int = 20             # at most this many extra steps at the last waypoint
    settle_err: float = 0.005          # stop settling once the 7-D pose error is below this
    keep_err: float = 0.05             # keep a bridge whose final 7-D pose error is <= this
    close_steps: int = 6               # stage_matched: steps holding still, gripper closing, before moving
    max_drift_m: float = 0.08          # stage_matched: carried object's max shift relative to the gripper, m
    select: str = "all"                # all, cmi (low-CMI tuples) or random (same size as cmi)
    tuples: str = ""                   # low_cmi.json of tools/cmi.py (cmi; random takes its size)
    max_tuples: int = 0                # use the N lowest-CMI tuples (0 = all)
    window: int = 2                    # cmi: source step within this many steps of a tuple's step
    random_keep: int = 0               # random: subset size (0 = what --select cmi keeps)
    seed: int = 0                      # seed of the random selection
    limit: int = 0                     # run at most this many new bridges, then stop (0 = all)
    envs: int = 8                      # envs of the private daemon
    threads: int = 2                   # physics threads of the private daemon
    lcm_url: str = ""                  # use the daemon on this bus ("" = start a private one)
    sim_id: str = "steergen"           # id of the daemon to use
    timeout_s: float = 30.0            # give up if the sim says nothing for this long
    save_every_s: float = 5.0          # manifest flush period while running
    shard: str = ""                    # I/N: run only every N-th bridge of the plan from the I-th (tools/shards.py); "" = all
    merge_shards: str = ""             # comma list of the N --shard output dirs of this run: join them into --out
    cameras: str = ""                  # comma list of cameras to record (e.g. agentview,wrist; "" = none)
    camera_size: int = 224             # with --cameras: square image size of the private sim, px (128..256)

    def check(self) -> None:
        cli.in_file("--demos", self.demos)
        cli.out_dir("--out", self.out)
        cli.choice("--mode", self.mode, ("step_matched", "stage_matched"))
        parse_pairs(self.pairs, cli.MAX_TASKS)            # again with the dataset's task count in plan()
        if ":" in self.steps:
            cli.slice_steps("--steps", self.steps)
        elif not all(x.strip().isdigit() for x in self.steps.split(",")):
            raise UserError(f"--steps {self.steps!r}: want start:stop[:stride] or a comma list of steps >= 0")
        cli.choice("--gripper", self.gripper, ("target", "open"))
        cli.choice("--select", self.select, ("all", "cmi", "random"))
        if self.tuples:
            cli.in_file("--tuples", self.tuples)
        elif self.select == "cmi" or (self.select == "random" and not self.random_keep):
            raise UserError(f"--select {self.select} needs --tuples low_cmi.json"
                            + (" (or --random-keep M)" if self.select == "random" else ""))
        for name in ("demo_pairs", "max_candidates", "follow_steps"):
            cli.positive("--" + name.replace("_", "-"), getattr(self, name))
        for name in ("max_pos_m", "max_quat", "max_drift_m", "timeout_s"):
            cli.positive("--" + name.replace("_", "-"), getattr(self, name))
        for name in ("grasp_opening_m", "settle_steps", "settle_err", "keep_err", "close_steps", "max_tuples",
                     "window", "random_keep", "seed", "limit", "save_every_s"):
            cli.nonneg("--" + name.replace("_", "-"), getattr(self, name))
        cli.in_range("--envs", self.envs, 1, 4096)
        cli.in_range("--threads", self.threads, 1, 256)
        if not self.sim_id:
            raise UserError("--sim-id must not be empty")
        log_to_dataset.check_camera_flags(self.cameras, self.camera_size)
        shards.check_flags(self.shard, self.merge_shards)


# ---------------------------------------------------------------- execution
def physics_state(a: dict, f: int) -> physics_state_t:
    s = physics_state_t()
    s.utime, s.time_s = 0, float(a["state_time_s"][f])
    for k in ("qpos", "qvel", "qacc_warmstart", "ctrl", "act"):
        setattr(s, k, a["state_" + k][f].tolist())
    s.mocap_pos, s.mocap_quat = a["state_mocap_pos"][f].tolist(), a["state_mocap_quat"][f].tolist()
    s.nq, s.nv, s.nu, s.na, s.nmocap = len(s.qpos), len(s.qvel), len(s.ctrl), len(s.act), len(s.mocap_pos)
    return s


class Job:
    """One bridge in one env: answers its observations, decides when it is over."""

    def __init__(self, b: dict, args: Args, instr_b: str, task_b: int):
        self.b, self.args, self.task_b = b, args, task_b
        self.episode = zlib.crc32(b["id"].encode()) & 0x7FFFFFFF
        self.W = waypoints(b["waypoints"]["start"][:3], b["waypoints"]["start"][3:], b["waypoints"]["end"][:3],
                           b["waypoints"]["end"][3:], args.max_pos_m, args.max_quat)
        self.W[0] = b["waypoints"]["start"]
        carry = args.mode == "stage_matched"     # the fingers hold A's object: close on it, check it stays
        self.phase = "close" if carry and args.close_steps > 0 else "track"
        self.i, self.k, self.n_bridge, self.n_follow, self.answered = 1, 0, 0, 0, -1
        self.obj = OBJECT_OF_TASK.get(b["pair"][0]) if carry else None
        self.grip0 = None
        self.result: dict = {}
        self.expert = Expert()
        self.events: list = []
        self.instr_b = instr_b

    def grip_offset(self, o):
        if self.obj is None or self.obj not in o.object_names:
            return None
        return np.array(o.object_pose[list(o.object_names).index(self.obj)][:3]) - np.array(o.eef_pos)

    def answer(self, o):
        """An action_chunk_t answering o, or None when the episode should be closed."""
        p, q, a = np.array(o.eef_pos), np.array(o.eef_quat), self.args
        if self.phase == "close":
            if self.k < a.close_steps:
                self.k += 1
                return self.chunk(o, track_action(p, q, self.W[0], self.b["gripper"]), bridge=True)
            self.phase = "track"
        if self.phase == "track":
            if self.grip0 is None:
                self.grip0 = self.grip_offset(o)
            n = len(self.W)
            while self.i < n - 1 and pose_err(p, q, self.W[self.i]) <= min(a.max_pos_m, a.max_quat):
                self.i += 1     # already there: skip ahead
            if self.i < n - 1:
                self.i += 1     # one waypoint per step
                return self.chunk(o, track_action(p, q, self.W[self.i - 1], self.b["gripper"]), bridge=True)
            self.phase, self.k = "settle", 0
        if self.phase == "settle":
            err = pose_err(p, q, self.W[-1])
            if err > a.settle_err and self.k < a.settle_steps:
                self.k += 1
                return self.chunk(o, track_action(p, q, self.W[-1], self.b["gripper"]), bridge=True)
            g = self.grip_offset(o)
            drift = None if g is None or self.grip0 is None else float(np.linalg.norm(g - self.grip0))
            held = self.obj is None or (o.gripper_opening_m > a.grasp_opening_m and drift is not None
                                        and drift <= a.max_drift_m)
            why = ("pose error" if err > a.keep_err else "object lost" if not held else
                   "no motion (already at the target)" if self.n_bridge == 0 and not a.follow_target else None)
            ok = why is None
            pos_err = float(np.linalg.norm(p - self.W[-1][:3]))
            self.result = {"final_error": round(err, 6), "pos_err_m": round(pos_err, 6),
                           "quat_dist": round(quat_dist(q, self.W[-1][3:]), 6), "bridge_steps": self.n_bridge,
                           "end_step": int(o.step), "object_drift_m": None if drift is None else round(drift, 6),
                           "kept": ok, "reason": why}
            if not (ok and a.follow_target):
                return None
            self.phase = "follow"
        if self.phase == "follow":
            if o.task_success[self.task_b] or self.n_follow >= a.follow_steps:
                self.result.update(target_success=bool(o.task_success[self.task_b]), follow_steps=self.n_follow)
                if not o.task_success[self.task_b]:
                    self.result.update(kept=False, reason="target task failed")
                return None
            c = self.expert.chunk_for(o)
            if c is None:
                self.result.update(kept=False, reason="expert has no answer", target_success=False)
                return None
            self.n_follow += 1
            return c
        return None

    def chunk(self, o, action, bridge: bool) -> action_chunk_t:
        self.n_bridge += bridge
        c = action_chunk_t()
        c.utime, c.sim_id, c.env_id, c.episode_id, c.obs_step = now_us(), o.sim_id, o.env_id, o.episode_id, o.step
        c.instruction, c.action_space, c.horizon, c.dim, c.n_execute = o.instruction, action_chunk_t.EEF_DELTA, 1, 7, 1
        c.actions = [[float(v) for v in action]]
        return c


def run_jobs(args: Args, url: str, todo: list, a: dict, meta: dict, finish) -> None:
    bus = Bus(url)
    sim = SimClient(bus, args.sim_id, timeout_s=args.timeout_s)
    info = sim.wait_info()
    if list(info.task_instructions) != list(meta["task_instructions"]):
        raise UserError(f"sim {args.sim_id} runs other tasks than the demos ({list(info.task_instructions)})")
    info_bytes, running, last = info.encode(), {}, [time.time()]
    queues = {e: [b for i, b in todo if i % info.n_envs == e] for e in range(info.n_envs)}  # fixed env per bridge
    budget = [args.limit or len(todo)]

    def start(env: int) -> None:
        b = queues[env].pop(0)
        budget[0] -= 1
        B = b["pair"][1]
        job = Job(b, args, meta["task_instructions"][B], B)
        extra = args.close_steps + job.W.shape[0] + args.settle_steps + (args.follow_steps if args.follow_target else 0)
        c = sim_command_t()
        c.utime, c.sim_id, c.env_id, c.request_id = now_us(), args.sim_id, env, job.episode
        c.command, c.episode_id, c.instruction = sim_command_t.SET_STATE, job.episode, job.instr_b
        c.step, c.state = b["source"]["step"], physics_state(a, b["source"]["frame"])
        c.step_limit = c.step + extra + 5
        data = c.encode()
        job.events += [(now_us(), SIM_INFO, info_bytes), (now_us(), SIM_CMD, data)]
        running[env] = job
        bus.lc.publish(SIM_CMD, data)

    def on_obs(ch, data):
        o = decode(observation_t, data)
        last[0] = time.time()
        job = running.get(o.env_id)
        if o.sim_id != args.sim_id or job is None or o.episode_id != job.episode or o.step <= job.answered:
            return      # another sim / env / episode, or a re-published observation
        job.answered = o.step
        job.events.append((o.utime, ch, data))
        if o.queued_actions or o.episode_over:
            return
        c = job.answer(o)
        if c is None:
            cmd = sim_command_t()
            cmd.utime, cmd.sim_id, cmd.env_id, cmd.request_id = now_us(), args.sim_id, o.env_id, job.episode
            cmd.command, cmd.episode_id, cmd.state = sim_command_t.CLOSE, job.episode, physics_state_t()
            data = cmd.encode()
        else:
            data = c.encode()
        job.events.append((now_us(), SIM_CMD if c is None else ACTION, data))
        bus.lc.publish(SIM_CMD if c is None else ACTION, data)

    def on_event(ch, data):
        e = decode(event_t, data)
        job = running.get(e.env_id)
        if e.sim_id != args.sim_id or job is None or e.episode_id != job.episode:
            return
        last[0] = time.time()
        job.events.append((e.utime, ch, data))
        if e.type in (event_t.REJECTED_INPUT, event_t.ERROR):
            print(f"\nwarning: bridge {job.b['id']}: {e.message}", file=sys.stderr)
        if e.type != event_t.EPISODE_END:
            return
        if not job.result:
            job.result = {"kept": False, "reason": f"episode ended early ({e.message})"}
        del running[e.env_id]
        try:
            finish(job)
        except OSError as err:   # a full disk is fatal on purpose (UserError passes the bus's guard)
            raise UserError(f"cannot write a bridge's results: {err}") from None

    def on_image(ch, data, img):
        job = running.get(img.env_id)
        if img.sim_id == args.sim_id and job is not None and img.episode_id == job.episode:
            job.events.append((img.utime, ch, data))

    bus.subscribe_raw(OBS, on_obs)        # undecodable messages, failing handlers: counted (simbus.Bus)
    bus.subscribe_raw(EVENT, on_event)
    log_to_dataset.subscribe_images(bus, args.cameras, on_image)
    while running or (budget[0] > 0 and any(queues.values())):
        for env in range(info.n_envs):
            if env not in running and queues.get(env) and budget[0] > 0:
                start(env)
        bus.handle(0.05)
        if time.time() - last[0] > args.timeout_s:
            raise UserError(f"sim {args.sim_id} silent for {args.timeout_s:.0f} s; {len(running)} bridges lost; "
                            "re-run the same command to resume")


def read_manifest(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: unreadable ({e}); use another --out") from None


def other_settings(m: dict, config: dict, ignore: tuple = ()) -> list[str]:
    """The result-changing settings (not RUNTIME or ignore) in which manifest m differs from config."""
    old = {"shard": "", "cameras": "", "camera_size": Args.camera_size,   # manifests from before --shard /
           **m.get("config", {})}                                             # --cameras: unsharded, none
    old, new = ({k: v for k, v in c.items() if k not in RUNTIME + ignore} for c in (old, config))
    if m.get("format_version") != FORMAT_VERSION:
        return ["format"]
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))


def load_manifest(path: Path, config: dict) -> dict:
    if not path.exists():
        return {"bridges": {}}
    m = read_manifest(path)
    diff = other_settings(m, config)
    if diff == ["shard"]:
        raise UserError(f"{path} was made with {shards.describe(m['config'].get('shard', ''))}, this run has "
                        f"{shards.describe(config['shard'])}; use another --out")
    if diff:
        raise UserError(f"{path} was made with other settings ({', '.join(diff)}); use another --out")
    return m


def merge(args: Args, config: dict, keys: list[str], out: Path, done: dict) -> None:
    """--merge-shards: the bridge records and logs of the N complete shards of this run into out and done."""
    dirs = [Path(d) for d in args.merge_shards.split(",")]
    if out.resolve() in [d.resolve() for d in dirs]:
        raise UserError(f"--merge-shards: --out {out} is one of the shards; use another --out")
    ms = []
    for d in dirs:
        m = read_manifest(d / "manifest.json")
        diff = other_settings(m, config, ignore=("shard", "out", "demos"))   # demos_sha256 names the demos
        if diff:
            raise UserError(f"--merge-shards: {d} was made with other settings ({', '.join(diff)})")
        ms.append(m)
    shards.check_complete("--merge-shards", [m["config"].get("shard", "") for m in ms])
    digest = shards.keys_sha256(keys)
    for d, m in zip(dirs, ms):
        spec = m["config"]["shard"]
        if m.get("shard", {}).get("plan_sha256") != digest:
            raise UserError(f"--merge-shards: {d} (--shard {spec}) planned other bridges than this run")
        if not m.get("complete"):
            raise UserError(f"--merge-shards: {d} (--shard {spec}) is not complete; re-run its command to finish it")
        for i in shards.take(keys, spec):
            rec = m["bridges"].get(i)
            if rec is None:
                raise UserError(f"--merge-shards: {d} (--shard {spec}) has no record of bridge {i}")
            if rec.get("log"):
                try:
                    data = (d / rec["log"]).read_bytes()
                    if not (out / rec["log"]).is_file() or (out / rec["log"]).read_bytes() != data:
                        lcmlog.write_atomic(str(out / rec["log"]), data)
                except OSError as e:
                    raise UserError(f"--merge-shards: cannot copy {d / rec['log']}: {e}") from None
            done[i] = rec
    print(f"steergen: merged {len(keys)} bridges from {len(dirs)} shards into {out}", file=sys.stderr)


def main(args: Args) -> int:
    try:
        a, meta = dataset.load(args.demos)
        digest = hashlib.sha256(Path(args.demos).read_bytes()).hexdigest()
    except (OSError, ValueError) as e:
        raise UserError(f"cannot read demos {args.demos}: {e}") from None
    n_tasks = len(meta["task_instructions"])
    select([], {}, args)                       # check the selection options before running anything
    config = dict(asdict(args), demos_sha256=digest)
    out = Path(args.out)
    manifest = load_manifest(out / "manifest.json", config)
    bridges = plan(a, n_tasks, args)
    if not bridges:
        raise UserError(f"no bridges to plan for --mode {args.mode} --pairs {args.pairs} from {args.demos}")
    keys = [b["id"] for b in bridges]          # the run's canonical key list: the plan, in plan order
    shard = {}
    if args.shard:
        i_n = shards.parse("--shard", args.shard)
        shard = {"spec": args.shard, "index": i_n[0], "count": i_n[1], "plan_bridges": len(keys),
                 "plan_sha256": shards.keys_sha256(keys)}
        bridges = shards.take(bridges, args.shard)
    done = manifest["bridges"]
    if args.merge_shards:
        out.mkdir(parents=True, exist_ok=True)
        merge(args, config, keys, out, done)
    # position i in this run's bridge list (the plan, or the shard's part of it) fixes the env: i % n_envs
    todo = [(i, b) for i, b in enumerate(bridges) if b["id"] not in done]
    t0, n_new, dirty, flushed = time.time(), [0], [False], [time.time()]
    prog = cli.Progress()

    def save(complete: bool) -> None:
        ids = {b["id"] for b in bridges}
        results = {i: r for i, r in done.items() if i in ids}
        chosen, summary = select(bridges, results, args)
        for i, r in done.items():
            r["selected"] = i in chosen
        body = {"format": "resteer-steergen", "format_version": FORMAT_VERSION, "config": config,
                "complete": complete, "planned": len(bridges), "finished": len(results), "selection": summary,
                "bridges": {i: done[i] for i in sorted(done)}, **({"shard": shard} if shard else {})}
        lcmlog.write_atomic(str(out / "manifest.json"), json.dumps(body, indent=1, sort_keys=True).encode() + b"\n")
        manifest.update(body)

    def finish(job: Job) -> None:
        b, r = job.b, job.result
        rec = {k: b[k] for k in ("pair", "source", "target", "gripper", "cost", "waypoints")}
        rec.update(episode_id=job.episode, **{k: r.get(k) for k in (
            "kept", "reason", "final_error", "pos_err_m", "quat_dist", "object_drift_m", "bridge_steps", "end_step",
            "target_success", "follow_steps")}, log=None)
        if r.get("kept"):
            rec["log"] = f"logs/{b['id']}.lcmlog.zst"
            lcmlog.write(str(out / rec["log"]), job.events)
        done[b["id"]] = rec
        n_new[0] += 1
        dirty[0] = True
        if time.time() - flushed[0] > args.save_every_s:
            save(False)
            flushed[0], dirty[0] = time.time(), False
        rate = n_new[0] / max(time.time() - t0, 1e-9)
        prog(f"steergen: {len(bridges) - len(todo) + n_new[0]}/{len(bridges)} bridges, {rate:.1f}/s")

    print(f"steergen: {len(bridges)} bridges planned, {len(todo)} to run", file=sys.stderr)
    if todo:
        url, proc = args.lcm_url, None
        if not url:
            url = procs.private_url(7900, 800)
            proc = procs.start_sim(url, sim_id=args.sim_id, envs=args.envs, threads=args.threads,
                                   extra=log_to_dataset.sim_camera_args(args.cameras, args.camera_size))
        try:
            run_jobs(args, url, todo, a, meta, finish)
        finally:
            procs.stop(proc)
            prog.done()
            out.mkdir(parents=True, exist_ok=True)
            save(False)
    complete = all(b["id"] in done for b in bridges)
    save(complete)
    report(bridges, done)
    logs = sorted(str(out / done[b["id"]]["log"]) for b in bridges if done.get(b["id"], {}).get("selected"))
    if shard:
        print(f"steergen: shard {args.shard} {'complete' if complete else 'incomplete (--limit); re-run to finish'};"
              " when all are complete, join them: the same command without --shard, with"
              " --merge-shards DIR0,DIR1,... and a new --out", file=sys.stderr)
    elif not logs:
        print("warning: no selected bridges; no dataset written", file=sys.stderr)
    elif complete:
        log_to_dataset.main(log_to_dataset.Args(inputs=logs, out=str(out / "steergen.rsd.zst"), source="steergen",
                                                images=bool(args.cameras)))
    else:
        print("steergen: incomplete (--limit); re-run to finish and write the dataset", file=sys.stderr)
    return 0


def report(bridges: list[dict], done: dict) -> None:
    rows: dict = {}
    for b in bridges:
        r = rows.setdefault(tuple(b["pair"]), [0, 0, 0, 0])
        d = done.get(b["id"])
        r[0] += 1
        r[1] += d is not None
        r[2] += bool(d and d["kept"])
        r[3] += bool(d and d.get("selected"))
    print("| A | B | planned | run | kept | kept fraction | selected |\n|---|---|---|---|---|---|---|")
    for (A, B), (n, ran, kept, sel) in sorted(rows.items()):
        print(f"| {A} | {B} | {n} | {ran} | {kept} | {kept / ran if ran else 0:.2f} | {sel} |")


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
