"""Collect scripted demonstrations as one zstd-compressed LCM log per episode.

    .venv/bin/python tools/collect_demos.py --per-task 50 --out data/demos
    .venv/bin/python tools/collect_demos.py --scene droid_kitchen --per-task 50 --out data/droid_demos
    .venv/bin/python tools/log_to_dataset.py data/demos --out data/demos.rsd.zst
    # on a cluster: N shards (same flags plus --shard I/N, each its own --out), joined, then converted
    .venv/bin/python tools/collect_demos.py --per-task 50 --shard 0/2 --out data/demos.0   # and 1/2 -> data/demos.1
    .venv/bin/python tools/collect_demos.py --per-task 50 --merge-shards data/demos.0,data/demos.1 --out data/demos

Starts a private sim daemon (--envs, --threads), or uses a running one (--lcm-url,
--sim-id), and drives every env with the scripted expert (tools/expert.py). Each
task runs --per-task episodes from distinct layout seeds (seeds.demo: seed_base + 1000 *
task + k, the demo namespace, disjoint from every evaluation's); an episode stops at the first step its task's predicate holds. Successes
are written to <out>/<task>/<seed>.lcmlog.zst (atomically); failures are listed
per task. <out>/manifest.json records the configuration and every finished seed,
so re-running the same command resumes where it stopped (a finished episode is not run again:
a success whose log is missing is).
--cameras agentview,wrist (--camera-size 128..256, default 224) starts the private sim publishing those cameras
at every control step and keeps each episode's frames (RESTEER_IMAGE_<CAMERA>) in its log, for
log_to_dataset.py --images; with --lcm-url the sim must have been started with them (--camera-hz = the control rate).

--shard I/N collects only episodes I, I + N, I + 2N, ... of the run's canonical episode list (the
--tasks in order, then k = 0 .. --per-task - 1; tools/shards.py) into its own --out, a normal resumable
directory whose manifest records the shard (a re-run into another shard's or an unsharded directory is
refused). --merge-shards D0,D1,... (the N shard directories, any order, with the same flags otherwise)
checks that they are the N complete shards of this run and copies their episodes and logs into --out
(no sim needed): the directory the unsharded run gives, so log_to_dataset.py on it writes the same
dataset, byte for byte. (log_to_dataset.py on the shard directories themselves would not: it reads
logs in path order, shard by shard.)
"""
from __future__ import annotations

import blas_pin  # noqa: F401  (first: the same OpenBLAS kernels on every CPU)
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cli
import lcmlog
import log_to_dataset
import procs
import seeds
import shards
from cli import UserError
from expert import SCRIPTS, Expert
from simbus import ACTION, EVENT, OBS, SIM_CMD, SIM_INFO, Bus, SimClient, decode, now_us

from resteer import event_t, observation_t, sim_command_t

FORMAT_VERSION = 1


@dataclass
class Args:
    out: str = "data/demos"      # output directory (per-task folders + manifest.json)
    per_task: int = 50           # episodes (distinct layout seeds) per task
    tasks: str = "all"           # comma list of task names (the scene's expert TASKS), or "all"
    scene: str = "libero_goal"   # scene of the private daemon: libero_goal | droid_kitchen
    seed_base: int = 0           # layout seeds of task t: seed_base + 1000 * t + k
    randomize: bool = True       # per-episode approach offsets, speeds and action noise
    expert_seed: int = 0         # seed of the expert's randomization
    step_limit: int = 300        # steps per episode
    warmup_steps: int = 10       # zero-action steps after reset
    envs: int = 8                # envs of the private daemon
    threads: int = 2             # physics threads of the private daemon
    lcm_url: str = ""            # use the daemon on this bus ("" = start a private one)
    sim_id: str = "collect"      # id of the daemon to use
    timeout_s: float = 30.0      # give up if the sim says nothing for this long
    shard: str = ""              # I/N: run only every N-th episode of the run from the I-th (tools/shards.py); "" = all
    merge_shards: str = ""       # comma list of the N --shard output dirs of this run: join them into --out
    cameras: str = ""            # comma list of cameras to record (e.g. agentview,wrist; "" = none)
    camera_size: int = 224       # with --cameras: square image size of the private sim, px (128..256)

    def check(self) -> None:
        if self.scene not in SCRIPTS:
            raise UserError(f"--scene {self.scene}: unknown scene (known: {', '.join(SCRIPTS)})")
        known = SCRIPTS[self.scene][0].TASKS
        for n in ([] if self.tasks == "all" else self.tasks.split(",")):
            if n not in known:
                raise UserError(f"--tasks: unknown task '{n}' (known: {', '.join(known)})")
        cli.in_range("--per-task", self.per_task, 1, seeds.MAX_DEMOS_PER_TASK)   # seeds.demo: k < 1000
        cli.in_range("--seed-base", self.seed_base, 0, seeds.MAX_SEED_BASE)  # inside the demo namespace
        cli.nonneg("--expert-seed", self.expert_seed)
        cli.positive("--step-limit", self.step_limit)
        cli.nonneg("--warmup-steps", self.warmup_steps)
        cli.in_range("--envs", self.envs, 1, 4096)
        cli.in_range("--threads", self.threads, 1, 256)
        cli.positive("--timeout-s", self.timeout_s)
        if not self.sim_id:
            raise UserError("--sim-id must not be empty")
        cli.out_dir("--out", self.out)
        log_to_dataset.check_camera_flags(self.cameras, self.camera_size)
        shards.check_flags(self.shard, self.merge_shards)


KEEP = ("per_task", "tasks", "scene", "seed_base", "randomize", "expert_seed", "step_limit", "warmup_steps",
        "cameras", "camera_size")  # + shard


def read_manifest(path: Path) -> dict:
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: unreadable ({e}); use another --out") from None
    m["config"].setdefault("scene", "libero_goal")     # manifests from before droid_kitchen
    m["config"].setdefault("shard", "")                # manifests from before --shard: unsharded
    m["config"].setdefault("cameras", "")              # manifests from before --cameras: none
    m["config"].setdefault("camera_size", Args.camera_size)
    return m


def load_manifest(path: Path, config: dict, shard: dict) -> dict:
    if not path.exists():
        return {"format": "resteer-demos", "format_version": FORMAT_VERSION, "config": config, "episodes": {},
                **({"shard": shard} if shard else {})}
    m = read_manifest(path)
    old = {k: m["config"].get(k) for k in KEEP}
    if old != {k: config[k] for k in KEEP}:
        raise UserError(f"{path} was made with other settings {old}; use another --out")
    if m["config"]["shard"] != config["shard"]:
        raise UserError(f"{path} was made with {shards.describe(m['config']['shard'])}, this run has "
                        f"{shards.describe(config['shard'])}; use another --out")
    return m


def log_path(out: Path, task: str, seed: int) -> Path:
    return out / task / f"{seed:06d}.lcmlog.zst"


def finished(manifest: dict, out: Path, job: tuple) -> bool:
    """In the manifest, and if a success its log is here (a manifest copied without all its logs is redone)."""
    e = manifest["episodes"].get(str(job[1]))
    return e is not None and (not e["success"] or log_path(out, *job).exists())


def merge(args: Args, config: dict, jobs: list, manifest: dict, out: Path) -> None:
    """--merge-shards: the episodes and logs of the N complete shards of this run into manifest and out."""
    dirs = [Path(d) for d in args.merge_shards.split(",")]
    if out.resolve() in [d.resolve() for d in dirs]:
        raise UserError(f"--merge-shards: --out {out} is one of the shards; use another --out")
    ms = [read_manifest(d / "manifest.json") for d in dirs]
    for d, m in zip(dirs, ms):
        old = {k: m["config"].get(k) for k in KEEP}
        if old != {k: config[k] for k in KEEP}:
            raise UserError(f"--merge-shards: {d} was made with other settings {old}")
    shards.check_complete("--merge-shards", [m["config"]["shard"] for m in ms])
    digest = shards.keys_sha256(jobs)
    for d, m in zip(dirs, ms):
        spec = m["config"]["shard"]
        if m.get("shard", {}).get("keys_sha256") != digest:
            raise UserError(f"--merge-shards: {d} (--shard {spec}) lists other episodes than this run")
        for job in shards.take(jobs, spec):
            if not finished(m, d, job):
                raise UserError(f"--merge-shards: {d} (--shard {spec}) has not finished {job[0]} seed {job[1]}; "
                                "re-run its command to finish it")
            e = m["episodes"][str(job[1])]
            if e["success"]:
                src, dst = log_path(d, *job), log_path(out, *job)
                try:
                    data = src.read_bytes()
                    if not dst.is_file() or dst.read_bytes() != data:
                        lcmlog.write_atomic(str(dst), data)
                except OSError as err:
                    raise UserError(f"--merge-shards: cannot copy {src}: {err}") from None
            manifest["episodes"][str(job[1])] = e
    try:
        lcmlog.write_atomic(str(out / "manifest.json"), json.dumps(manifest, indent=1).encode())
    except OSError as err:
        raise UserError(f"cannot write under {out}: {err}") from None
    print(f"collect: merged {len(jobs)} episodes from {len(dirs)} shards into {out}", file=sys.stderr)


def main(args: Args) -> int:
    if args.scene not in SCRIPTS:
        raise UserError(f"unknown scene '{args.scene}' (known: {', '.join(SCRIPTS)})")
    all_tasks = SCRIPTS[args.scene][0].TASKS
    names = list(all_tasks) if args.tasks == "all" else args.tasks.split(",")
    for n in names:
        if n not in all_tasks:
            raise UserError(f"unknown task '{n}' (known: {', '.join(all_tasks)})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    config = asdict(args)
    task_ids = {n: i for i, n in enumerate(all_tasks)}
    # the run's canonical episode list: --tasks in order, k = 0 .. per_task - 1 (the keys --shard splits)
    jobs = [(n, seeds.demo(args.seed_base, task_ids[n], k)) for n in names for k in range(args.per_task)]
    shard = {}
    if args.shard:
        i, n = shards.parse("--shard", args.shard)
        shard = {"spec": args.shard, "index": i, "count": n, "run_episodes": len(jobs),
                 "keys_sha256": shards.keys_sha256(jobs)}
    manifest = load_manifest(out / "manifest.json", config, shard)
    if args.merge_shards:
        merge(args, config, jobs, manifest, out)
    jobs = shards.take(jobs, args.shard)
    todo = [j for j in jobs if not finished(manifest, out, j)]
    if todo:
        proc = None
        url = args.lcm_url
        if not url:
            url = procs.private_url(7100, 800)
            proc = procs.start_sim(url, sim_id=args.sim_id, envs=args.envs, threads=args.threads, scene=args.scene,
                                   extra=log_to_dataset.sim_camera_args(args.cameras, args.camera_size, args.scene))
        try:
            run_jobs(args, url, todo, manifest, out, len(jobs), all_tasks)
        finally:
            procs.stop(proc)
    report(manifest, names, jobs)
    if args.shard:
        print(f"collect: shard {args.shard}; when all are complete, join them: the same command without --shard, "
              "with --merge-shards DIR0,DIR1,... and a new --out", file=sys.stderr)
    return 0


def run_jobs(args: Args, url: str, todo: list, manifest: dict, out: Path, total: int, all_tasks: dict) -> None:
    bus = Bus(url)
    sim = SimClient(bus, args.sim_id, timeout_s=args.timeout_s)
    info = sim.wait_info()
    info_bytes = info.encode()
    expert = Expert(args.randomize, args.expert_seed)
    running: dict[int, dict] = {}   # env -> {task, seed, events}
    free = list(range(info.n_envs))
    last_heard = [time.time()]
    t0, n_done = time.time(), 0

    def start(env: int) -> None:
        task, seed = todo.pop(0)
        text = all_tasks[task]
        c = sim_command_t()
        c.utime, c.sim_id, c.env_id, c.request_id = now_us(), args.sim_id, env, seed
        c.command, c.episode_id, c.layout_seed, c.instruction = sim_command_t.RESET, seed, seed, text
        c.step_limit, c.warmup_steps, c.stop_on_success = args.step_limit, args.warmup_steps, text
        data = c.encode()
        running[env] = {"task": task, "seed": seed, "events": [(now_us(), SIM_INFO, info_bytes),
                                                               (now_us(), SIM_CMD, data)]}
        bus.lc.publish(SIM_CMD, data)

    def on_obs(ch, data):
        o = decode(observation_t, data)
        last_heard[0] = time.time()
        job = running.get(o.env_id)
        if o.sim_id != args.sim_id or job is None or o.episode_id != job["seed"]:
            return
        job["events"].append((o.utime, ch, data))
        c = expert.chunk_for(o)
        if c is not None:
            cd = c.encode()
            job["events"].append((c.utime, ACTION, cd))
            bus.lc.publish(ACTION, cd)

    def on_event(ch, data):
        nonlocal n_done
        e = decode(event_t, data)
        job = running.get(e.env_id)
        if e.sim_id != args.sim_id or job is None or e.episode_id != job["seed"]:
            return
        job["events"].append((e.utime, ch, data))
        if e.type == event_t.REJECTED_INPUT or e.type == event_t.ERROR:
            print(f"\nwarning: {job['task']} seed {job['seed']}: {e.message}", file=sys.stderr)
        if e.type != event_t.EPISODE_END:
            return
        manifest["episodes"][str(job["seed"])] = {"task": job["task"], "success": bool(e.success),
                                                   "steps": e.step, "success_step": e.success_step}
        try:   # a full disk is fatal on purpose (UserError passes the bus's guard)
            if e.success:
                lcmlog.write(str(log_path(out, job["task"], job["seed"])), job["events"])
            lcmlog.write_atomic(str(out / "manifest.json"), json.dumps(manifest, indent=1).encode())
        except OSError as err:
            raise UserError(f"cannot write under {out}: {err}") from None
        del running[e.env_id]
        free.append(e.env_id)
        n_done += 1

    def on_image(ch, data, img):
        job = running.get(img.env_id)
        if img.sim_id == args.sim_id and job is not None and img.episode_id == job["seed"]:
            job["events"].append((img.utime, ch, data))

    bus.subscribe_raw(OBS, on_obs)        # undecodable messages, failing handlers: counted (simbus.Bus)
    bus.subscribe_raw(EVENT, on_event)
    log_to_dataset.subscribe_images(bus, args.cameras, on_image)
    done_before = total - len(todo)
    shown = [-1]
    prog = cli.Progress()
    while todo or running:
        while free and todo:
            start(free.pop(0))
        bus.handle(0.05)
        if time.time() - last_heard[0] > args.timeout_s:
            raise UserError(f"sim {args.sim_id} silent for {args.timeout_s:.0f} s; {len(running)} episodes "
                            "lost; re-run the same command to resume")
        if n_done != shown[0]:
            shown[0] = n_done
            rate = n_done / max(time.time() - t0, 1e-9)
            prog(f"collect: {done_before + n_done}/{total} episodes, {rate:.1f}/s")
    prog.done()


def report(manifest: dict, names: list, jobs: list) -> None:
    print("| task | demos kept | attempts | failed seeds |\n|---|---|---|---|")
    for n in names:
        eps = [(s, manifest["episodes"].get(str(s))) for t, s in jobs if t == n]
        ok = sum(1 for _, e in eps if e and e["success"])
        failed = [s for s, e in eps if e and not e["success"]]
        print(f"| {n} | {ok} | {len(eps)} | {' '.join(map(str, failed)) or '-'} |")
        if failed:
            print(f"collect: {n}: {len(failed)} failed seeds: {failed}", file=sys.stderr)


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
