"""Collect scripted demonstrations as one zstd-compressed LCM log per episode.

    .venv/bin/python tools/collect_demos.py --per-task 50 --out data/demos
    .venv/bin/python tools/collect_demos.py --scene droid_kitchen --per-task 50 --out data/droid_demos
    .venv/bin/python tools/log_to_dataset.py data/demos --out data/demos.rsd.zst

Starts a private sim daemon (--envs, --threads), or uses a running one (--lcm-url,
--sim-id), and drives every env with the scripted expert (tools/expert.py). Each
task runs --per-task episodes from distinct layout seeds (seeds.demo: seed_base + 1000 *
task + k, the demo namespace, disjoint from every evaluation's); an episode stops at the first step its task's predicate holds. Successes
are written to <out>/<task>/<seed>.lcmlog.zst (atomically); failures are listed
per task. <out>/manifest.json records the configuration and every finished seed,
so re-running the same command resumes where it stopped.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cli
import lcmlog
import procs
import seeds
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


def load_manifest(path: Path, config: dict) -> dict:
    if not path.exists():
        return {"format": "resteer-demos", "format_version": FORMAT_VERSION, "config": config, "episodes": {}}
    m = json.loads(path.read_text())
    keep = ("per_task", "tasks", "scene", "seed_base", "randomize", "expert_seed", "step_limit", "warmup_steps")
    m["config"].setdefault("scene", "libero_goal")     # manifests from before droid_kitchen
    old = {k: m["config"].get(k) for k in keep}
    if old != {k: config[k] for k in keep}:
        raise UserError(f"{path} was made with other settings {old}; use another --out")
    return m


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
    manifest = load_manifest(out / "manifest.json", config)
    task_ids = {n: i for i, n in enumerate(all_tasks)}
    jobs = [(n, seeds.demo(args.seed_base, task_ids[n], k)) for n in names for k in range(args.per_task)]
    # done = in the manifest and its log is here (a manifest copied without all its logs is redone)
    todo = [j for j in jobs if str(j[1]) not in manifest["episodes"] or not (out / j[0] / f"{j[1]:06d}.lcmlog.zst").exists()]
    proc = None
    url = args.lcm_url
    if not url:
        url = procs.private_url(7100, 800)
        proc = procs.start_sim(url, sim_id=args.sim_id, envs=args.envs, threads=args.threads, scene=args.scene)
    try:
        run_jobs(args, url, todo, manifest, out, len(jobs), all_tasks)
    finally:
        procs.stop(proc)
    report(manifest, names, jobs)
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
                lcmlog.write(str(out / job["task"] / f"{job['seed']:06d}.lcmlog.zst"), job["events"])
            lcmlog.write_atomic(str(out / "manifest.json"), json.dumps(manifest, indent=1).encode())
        except OSError as err:
            raise UserError(f"cannot write under {out}: {err}") from None
        del running[e.env_id]
        free.append(e.env_id)
        n_done += 1

    bus.subscribe_raw(OBS, on_obs)        # undecodable messages, failing handlers: counted (simbus.Bus)
    bus.subscribe_raw(EVENT, on_event)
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
