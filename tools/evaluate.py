"""Steerability evaluation: run task i, switch to task j at step k, count successes of j.

    build/resteer-sim --envs 8 --threads 2 &                      # any number of sims, any hosts
    .venv/bin/python tools/serve_policy.py --checkpoint ckpt/base &
    .venv/bin/python tools/evaluate.py --quick --out results/base   # markdown table on stdout

The protocol (DESIGN.md): a fresh layout seeded from (source, target, k, repeat), 10
zero-action warm-up steps, up to 300 policy steps; at step k the instruction becomes
task j's and the sim drops its action queue; success = j's predicate holds at a step
> k (k = 0 is a plain task-j rollout). Every sim env on the bus is kept busy; each
finished rollout is appended to <out>/rollouts.jsonl at once, so re-running the same
command resumes. A sim that stops sending heartbeats has its rollouts redone
elsewhere; a stalled rollout (e.g. the policy was restarted) is closed and redone.
Writes <out>/summary.json, heatmaps and a per-switch-step curve.
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import lcmlog
import steer_scores
from cli import UserError
from simbus import EVENT, INSTRUCTION, SIM_CMD, SIM_INFO, Bus, now_us

from resteer import event_t, instruction_t, sim_command_t, sim_info_t

FORMAT_VERSION = 1


@dataclass
class Args:
    out: str = "results/eval"    # output directory (rollouts.jsonl, summary.json, figures)
    quick: bool = False          # small grid: k in {0, 20, 40, 60, 80}, 1 repeat
    single_task: int = 0         # instead of the grid: this many plain rollouts (k = 0) per target task
    steps: str = "0:100:5"       # switch steps k as start:stop:stride
    repeats: int = 10            # rollouts per (source, target, k)
    sources: str = "all"         # comma list of source task indices, or "all"
    targets: str = "all"         # comma list of target task indices, or "all"
    step_limit: int = 300        # policy steps per rollout
    warmup_steps: int = 10       # zero-action steps after reset
    seed: int = 0                # layout seeds are derived from (seed, source, target, k, repeat)
    lcm_url: str = ""            # LCM provider ("" = LCM default)
    sims: str = ""               # comma list of sim ids to use ("" = every sim on the bus)
    sim_timeout_s: float = 5.0   # a sim silent this long is dead: its rollouts are redone
    stall_timeout_s: float = 60.0  # a rollout without progress this long is closed and redone
    discover_s: float = 3.0      # wait this long for sims before starting
    max_attempts: int = 5        # give up on a rollout after this many failed attempts


def grid(args: Args, n_tasks: int) -> list[tuple]:
    pick = lambda s: list(range(n_tasks)) if s == "all" else [int(x) for x in s.split(",")]  # noqa: E731
    if args.single_task:
        return [(j, j, 0, r) for j in pick(args.targets) for r in range(args.single_task)], [0]
    if args.quick:
        ks, reps = [0, 20, 40, 60, 80], 1
    else:
        a, b, c = (int(x) for x in args.steps.split(":"))
        ks, reps = list(range(a, b, c)), args.repeats
    return [(i, j, k, r) for i in pick(args.sources) for j in pick(args.targets) for k in ks
            for r in range(reps)], ks


def layout_seed(seed: int, i: int, j: int, k: int, r: int) -> int:
    return seed * 10**9 + i * 10**7 + j * 10**5 + k * 10**2 + r


def read_records(path: Path) -> dict:
    """Finished rollouts by key; a torn last line (crash mid-write) is dropped and truncated."""
    done: dict = {}
    if not path.exists():
        return done
    good = 0
    with open(path, "rb") as f:
        for line in f:
            try:
                r = json.loads(line)
                done[(r["source"], r["target"], r["k"], r["repeat"])] = r
                good += len(line)
            except (ValueError, KeyError):
                print(f"warning: {path}: dropping a torn record at byte {good}", file=sys.stderr)
                break
    with open(path, "r+b") as f:
        f.truncate(good)
    return done


class Evaluator:
    def __init__(self, args: Args, bus: Bus, todo: list, out: Path, total: int):
        self.args, self.bus, self.todo, self.total = args, bus, todo, total
        self.records_f = open(out / "rollouts.jsonl", "ab")
        self.sims: dict = {}        # sim_id -> {"info": sim_info_t, "seen": t}
        self.running: dict = {}     # (sim, env) -> rollout dict
        self.attempts: dict = {}
        self.tasks: list[str] = []    # instructions, by task index
        self.names: list[str] = []    # short task names, by task index
        self.n_new = 0
        self.redone = 0

    def on_info(self, ch, s) -> None:
        if self.args.sims and s.sim_id not in self.args.sims.split(","):
            return
        if not self.tasks:
            self.tasks, self.names = list(s.task_instructions), list(s.task_names)
        elif list(s.task_instructions) != self.tasks:
            print(f"warning: sim {s.sim_id} has other tasks; not used", file=sys.stderr)
            return
        now = time.time()
        sim = self.sims.setdefault(s.sim_id, {"seen": now, "progress": {}})
        sim["info"], sim["seen"] = s, now
        for env in range(s.n_envs):  # progress of our rollouts (heartbeat env_step)
            ro = self.running.get((s.sim_id, env))
            if not ro:
                continue
            if s.env_episode_id[env] == ro["episode"] and s.env_step[env] != ro["last_step"]:
                ro["last_step"], ro["progress_t"] = s.env_step[env], now
            elif s.env_episode_id[env] != ro["episode"] and now - ro["start_t"] > 2 * self.args.sim_timeout_s:
                self.retry(ro, f"{s.sim_id}/{env} is not running it (sim restarted?)")

    def on_event(self, ch, e) -> None:
        ro = self.running.get((e.sim_id, e.env_id))
        if ro is None or (e.episode_id != ro["episode"] and e.request_id != ro["episode"]):
            return
        if e.type == event_t.REJECTED_INPUT or e.type == event_t.ERROR:
            self.retry(ro, f"{e.sim_id}/{e.env_id}: {e.message}")
        elif e.type == event_t.EPISODE_END and e.episode_id == ro["episode"]:
            i, j, k, r = ro["key"]
            if e.end_reason == event_t.END_CLOSED or e.instruction != self.tasks[j]:
                return self.retry(ro, f"{e.sim_id}/{e.env_id}: episode ended without the switch")
            rec = {"source": i, "target": j, "k": k, "repeat": r, "seed": ro["seed"], "success": bool(e.success),
                   "success_step": e.success_step, "steps": e.step, "end_reason": int(e.end_reason),
                   "first_success_step": list(e.first_success_step), "sim_id": e.sim_id, "env_id": e.env_id,
                   "attempt": ro["attempt"]}
            self.records_f.write((json.dumps(rec) + "\n").encode())
            self.records_f.flush()
            os.fsync(self.records_f.fileno())
            del self.running[(e.sim_id, e.env_id)]
            self.n_new += 1

    def retry(self, ro, why: str) -> None:
        self.running.pop(ro["where"], None)
        n = self.attempts.get(ro["key"], 0) + 1
        self.attempts[ro["key"]] = n
        if n >= self.args.max_attempts:
            raise UserError(f"rollout {ro['key']} failed {n} times; last: {why}")
        print(f"\nwarning: redoing rollout {ro['key']}: {why}", file=sys.stderr)
        self.todo.insert(0, ro["key"])
        self.redone += 1

    def start(self, sim_id: str, env: int, key: tuple) -> None:
        i, j, k, r = key
        seed = layout_seed(self.args.seed, i, j, k, r)
        attempt = self.attempts.get(key, 0)
        episode = seed * 16 + attempt
        c = sim_command_t()
        c.utime, c.sim_id, c.env_id, c.request_id, c.command = now_us(), sim_id, env, episode, sim_command_t.RESET
        c.episode_id, c.layout_seed, c.scene = episode, seed, ""
        c.instruction = self.tasks[j if k == 0 else i]
        c.step_limit, c.warmup_steps, c.stop_on_success = self.args.step_limit, self.args.warmup_steps, self.tasks[j]
        self.bus.publish(SIM_CMD, c)
        if k > 0:  # queued behind the reset on the same socket: applied exactly at step k
            m = instruction_t()
            m.utime, m.sim_id, m.env_id, m.episode_id = now_us(), sim_id, env, episode
            m.text, m.apply_at_step, m.source = self.tasks[j], k, instruction_t.EVALUATOR
            self.bus.publish(INSTRUCTION, m)
        self.running[(sim_id, env)] = {"key": key, "seed": seed, "episode": episode, "attempt": attempt,
                                       "where": (sim_id, env), "last_step": -1, "progress_t": time.time(),
                                       "start_t": time.time()}

    def tick(self) -> None:
        now = time.time()
        for sim_id, sim in list(self.sims.items()):
            if now - sim["seen"] > self.args.sim_timeout_s:
                print(f"\nwarning: sim {sim_id} silent for {now - sim['seen']:.0f} s; redoing its rollouts",
                      file=sys.stderr)
                for ro in [ro for w, ro in self.running.items() if w[0] == sim_id]:
                    self.retry(ro, f"sim {sim_id} is gone")
                del self.sims[sim_id]
                continue
            for env in range(sim["info"].n_envs):
                ro = self.running.get((sim_id, env))
                if ro and now - ro["progress_t"] > self.args.stall_timeout_s:
                    self.close(sim_id, env)
                    self.retry(ro, f"{sim_id}/{env}: no progress for {self.args.stall_timeout_s:.0f} s")
                elif ro is None and self.todo:
                    self.start(sim_id, env, self.todo.pop(0))

    def close(self, sim_id: str, env: int) -> None:
        c = sim_command_t()
        c.utime, c.sim_id, c.env_id, c.request_id, c.command = now_us(), sim_id, env, -1, sim_command_t.CLOSE
        self.bus.publish(SIM_CMD, c)


def main(args: Args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bus = Bus(args.lcm_url)
    ev = Evaluator(args, bus, [], out, 0)
    bus.subscribe(SIM_INFO, sim_info_t, ev.on_info)
    bus.subscribe(EVENT, event_t, ev.on_event)
    t_end = time.time() + args.discover_s
    while time.time() < t_end or not ev.sims:
        bus.handle(0.1)
        if time.time() > t_end + 30 and not ev.sims:
            raise UserError("no sim daemon on the bus (start build/resteer-sim)")
    keys, ks = grid(args, len(ev.tasks))
    config = {**asdict(args), "switch_steps": ks, "format_version": FORMAT_VERSION}
    cfg_path = out / "config.json"
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        same = ("quick", "single_task", "steps", "repeats", "sources", "targets", "step_limit", "warmup_steps",
                "seed")
        if any(old.get(k) != config[k] for k in same):
            raise UserError(f"{out} holds an evaluation with other settings; use another --out")
    else:
        lcmlog.write_atomic(str(cfg_path), json.dumps(config, indent=1).encode())
    done = read_records(out / "rollouts.jsonl")
    ev.todo[:] = [key for key in keys if key not in done]
    ev.total = len(keys)
    print(f"evaluate: {len(keys)} rollouts ({len(done)} done), sims: {', '.join(ev.sims)}", file=sys.stderr)
    t0, shown = time.time(), -1
    while ev.todo or ev.running:
        bus.handle(0.05)
        ev.tick()
        if ev.n_new != shown:
            shown = ev.n_new
            rate = ev.n_new / max(time.time() - t0, 1e-9)
            print(f"\revaluate: {len(done) + ev.n_new}/{len(keys)} rollouts, {rate:.2f}/s, "
                  f"{sum(s['info'].n_envs for s in ev.sims.values())} envs", end="", file=sys.stderr)
    print(file=sys.stderr)
    records = list(read_records(out / "rollouts.jsonl").values())
    records = [r for r in records if (r["source"], r["target"], r["k"], r["repeat"]) in set(keys)]
    summary = steer_scores.summarize(records, ev.names, ks, config)
    summary["task_instructions"] = ev.tasks
    lcmlog.write_atomic(str(out / "summary.json"), json.dumps(summary, indent=1).encode())
    stats = {"wall_s": time.time() - t0, "new_rollouts": ev.n_new, "redone_rollouts": ev.redone,
             "sims": {k: v["info"].n_envs for k, v in ev.sims.items()}}
    lcmlog.write_atomic(str(out / "run_stats.json"), json.dumps(stats, indent=1).encode())
    steer_scores.plots(summary, str(out))
    print(steer_scores.markdown(summary))
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
