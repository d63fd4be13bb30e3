"""Success rate of the scripted experts (tools/waypoints.py, tools/waypoints_droid.py) through the real daemon.

    unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' \
        sh .venv/bin/python bench/expert_success.py [--seeds 50] [--randomize] [--envs 8] [--threads 2] \
        [--scene droid_kitchen]

Starts build/resteer-sim on a private udpm port (run it inside `unshare --net` as above so the
multicast stays in the namespace), drives all envs concurrently from this process: whenever an env's
observation has queued_actions == 0 the expert computes one action (chunk of 1). An episode ends at the
step limit (300, warm-up 10) or when the expert is done plus 10 settle steps holding the gripper;
success = the task's predicate in the last observation. Seeds 0..N-1 per task (layouts come from the
seed). --randomize gives the expert a numpy Generator seeded per (seed, task) (state["rng"]).
Prints a markdown table (task | successes/N | mean steps) on stdout, progress on stderr.
"""
from __future__ import annotations

import blas_pin  # noqa: F401  (first: the same OpenBLAS kernels on every CPU)
import argparse
import subprocess
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

import procs
from expert import SCRIPTS, hold_action
from resteer import observation_t, sim_command_t
from simbus import OBS, Bus, SimClient, obs_dict


@dataclass
class Args:
    seeds: int = 50                  # seeds per task: 0..seeds-1
    envs: int = 8
    threads: int = 2
    randomize: bool = False          # pass state["rng"] (demonstration variety)
    port: int = 7841
    step_limit: int = 300
    warmup_steps: int = 10
    settle_steps: int = 10
    scene: str = "libero_goal"       # libero_goal | droid_kitchen
    tasks: list = field(default_factory=list)   # task names (default: all of the scene's)


def main(args: Args) -> dict:
    waypoints = SCRIPTS[args.scene][0]
    args.tasks = args.tasks or list(waypoints.TASKS)
    url = f"udpm://239.255.76.67:{args.port}?ttl=0"
    err = tempfile.TemporaryFile("w+")
    sim_id = "expert-bench"
    daemon = procs.start_sim(url, sim_id=sim_id, envs=args.envs, threads=args.threads, scene=args.scene,
                             stdout=subprocess.DEVNULL, stderr=err)
    try:
        bus = Bus(url)
        sim = SimClient(bus, sim_id)
        sim.wait_info()
        instructions = list(sim.info.task_instructions)
        jobs = deque((t, s) for t in args.tasks for s in range(args.seeds))
        total = len(jobs)
        res = {t: {} for t in args.tasks}
        envs: dict = {}
        next_episode = iter(range(1, 1 << 60))

        def start(e):
            if not jobs:
                envs[e] = None
                return
            task, seed = jobs.popleft()
            st = {}
            if args.randomize:
                st["rng"] = np.random.default_rng([seed, args.tasks.index(task), 12345])
            envs[e] = dict(task=task, seed=seed, episode=next(next_episode), st=st, settle=None, last=-1,
                           t=time.time(), sent=None)
            sim.command(sim_command_t.RESET, e, episode_id=envs[e]["episode"], layout_seed=seed,
                        instruction=waypoints.TASKS[task], step_limit=args.step_limit,
                        warmup_steps=args.warmup_steps, stop_on_success="")

        def finish(e, o):
            j = envs[e]
            k = instructions.index(waypoints.TASKS[j["task"]])
            res[j["task"]][j["seed"]] = (bool(o.task_success[k]), o.step)
            n = sum(len(v) for v in res.values())
            print(f"[{n}/{total}] {j['task']} seed {j['seed']}: "
                  f"{'ok' if o.task_success[k] else 'FAIL'} steps {o.step}", file=sys.stderr, flush=True)
            start(e)

        def on_obs(ch, o):
            if o.sim_id != sim_id:
                return
            e = o.env_id
            j = envs.get(e)
            if j is None or o.episode_id != j["episode"]:
                return
            j["t"] = time.time()
            if o.episode_over:
                return finish(e, o)
            if o.queued_actions != 0 or o.step <= j["last"]:
                return
            j["last"] = o.step
            if j["settle"] is None:
                a = waypoints.action(j["task"], obs_dict(o), j["st"])
                if j["st"].get("done"):
                    j["settle"] = args.settle_steps
            if j["settle"] is not None:
                if j["settle"] == 0:
                    return finish(e, o)
                j["settle"] -= 1
                a = hold_action(args.scene, o.gripper_command)
            a = np.clip(np.asarray(a, float), -1, 1)
            j["sent"] = (o, a)
            sim.send_chunk(o, [a], 1)

        bus.subscribe(OBS, observation_t, on_obs)
        for e in range(args.envs):
            start(e)
        t0 = time.time()
        while any(j is not None for j in envs.values()):
            bus.handle(0.2)
            now = time.time()
            for e, j in envs.items():      # a lost datagram: answer the same step again (late copies are dropped)
                if j is not None and now - j["t"] > 5:
                    j["t"] = now
                    if j["sent"] is not None and j["sent"][0].step == j["last"]:
                        sim.send_chunk(j["sent"][0], [j["sent"][1]], 1)
                    elif j["last"] < 0:
                        jobs.appendleft((j["task"], j["seed"]))
                        start(e)
        print(f"# {total} episodes in {time.time() - t0:.0f} s, randomize={args.randomize}", file=sys.stderr)
        sim.shutdown()
    finally:
        time.sleep(0.2)
        procs.stop(daemon, kill=True)
    print(f"| task ({args.scene}) | successes/{args.seeds} | mean steps |")
    print("|---|---|---|")
    for t in args.tasks:
        r = list(res[t].values())
        print(f"| {t} | {sum(ok for ok, _ in r)}/{len(r)} | {np.mean([n for _, n in r]):.0f} |")
    return res


def parse(argv=None) -> Args:
    d = Args()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=d.seeds)
    p.add_argument("--envs", type=int, default=d.envs)
    p.add_argument("--threads", type=int, default=d.threads)
    p.add_argument("--randomize", action="store_true")
    p.add_argument("--port", type=int, default=d.port)
    p.add_argument("--tasks", default="", help="comma list (default: all)")
    p.add_argument("--scene", default=d.scene, choices=sorted(SCRIPTS))
    a = p.parse_args(argv)
    return Args(seeds=a.seeds, envs=a.envs, threads=a.threads, randomize=a.randomize, port=a.port, scene=a.scene,
                **({"tasks": a.tasks.split(",")} if a.tasks else {}))


if __name__ == "__main__":
    main(parse())
