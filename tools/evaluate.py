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
--cells FILE runs exactly the rollouts listed there ([[source, target, k, repeat], ...])
instead of the grid. --record DIR writes each finished rollout's messages (sim info, its
events, observations, action chunks, the switch) as DIR/<key>.lcmlog.zst (record_name),
atomically and before its record, so a resumed run keeps them; a finished rollout whose
log is missing is run again (rollouts are deterministic per key). In-process use:
connect(args, out) once, then run_rollouts(ev, keys) per batch (tools/srbc.py).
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
from simbus import ACTION, EVENT, INSTRUCTION, OBS, SIM_CMD, SIM_INFO, Bus, now_us, peek_observation

from resteer import action_chunk_t, event_t, instruction_t, sim_command_t, sim_info_t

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
    cells: str = ""              # JSON file [[source, target, k, repeat], ...]: run these rollouts instead of the grid
    record: str = ""             # directory: each finished rollout's messages as <key>.lcmlog.zst
    record_success_only: bool = False  # with --record: record only successful rollouts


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


def read_cells(path: str, n_tasks: int) -> tuple[list[tuple], list[int], str]:
    """(keys, switch steps, sha256) of a --cells file; UserError on anything malformed."""
    import hashlib
    try:
        raw = Path(path).read_bytes()
        cells = json.loads(raw)
    except (OSError, ValueError) as e:
        raise UserError(f"--cells {path}: {e}") from None
    ok = isinstance(cells, list) and all(isinstance(c, list) and len(c) == 4 and all(type(x) is int for x in c)
                                         for c in cells)
    if not ok:
        raise UserError(f"--cells {path}: expected a JSON list of [source, target, k, repeat] integer lists")
    keys = [tuple(c) for c in cells]
    bad = [c for c in keys if not (0 <= c[0] < n_tasks and 0 <= c[1] < n_tasks and 0 <= c[2] < 1000
                                   and 0 <= c[3] < 100)]
    if bad:  # the layout seed formula needs k < 1000 and repeat < 100
        raise UserError(f"--cells {path}: bad cell {list(bad[0])} ({n_tasks} tasks, k < 1000, repeat < 100)")
    return keys, sorted({k[2] for k in keys}), hashlib.sha256(raw).hexdigest()


def record_name(key: tuple) -> str:
    """The file name of a recorded rollout (tools/evaluate.py --record)."""
    i, j, k, r = key
    return f"src{i:02d}_tgt{j:02d}_k{k:03d}_r{r:02d}.lcmlog.zst"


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
        self.out = out
        self.seq = 0                # arrival counter of recorded messages (a stable sort key)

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

    def keep(self, ro, order: int, channel: str, data: bytes) -> None:
        """Buffer one message of a recorded rollout; written sorted by (order, arrival)."""
        if ro is not None and "log" in ro:
            self.seq += 1
            ro["log"].append((order, self.seq, now_us(), channel, data))

    def on_obs_raw(self, ch, data: bytes) -> None:
        try:
            sim_id, env, episode, step = peek_observation(data)[:4]
        except ValueError:
            return
        ro = self.running.get((sim_id, env))
        if ro is not None and ro["episode"] == episode:
            self.keep(ro, step, ch, data)

    def on_action(self, ch, a) -> None:
        ro = self.running.get((a.sim_id, a.env_id))
        if ro is not None and ro["episode"] == a.episode_id:
            self.keep(ro, a.obs_step, ch, a.encode())

    def write_log(self, ro) -> None:
        info = self.sims.get(ro["where"][0], {}).get("info")
        msgs = ([(-2, 0, now_us(), SIM_INFO, info.encode())] if info is not None else []) + ro["log"]
        path = os.path.join(self.args.record, record_name(ro["key"]))
        lcmlog.write(path, [(t, ch, data) for _, _, t, ch, data in sorted(msgs, key=lambda m: m[:2])], level=3)

    def finished(self, key: tuple, done: dict) -> bool:
        """A rollout is done once recorded, and its log written if --record wants one."""
        rec = done.get(key)
        if rec is None or not self.args.record or (self.args.record_success_only and not rec["success"]):
            return rec is not None
        return os.path.exists(os.path.join(self.args.record, record_name(key)))

    def on_event(self, ch, e) -> None:
        ro = self.running.get((e.sim_id, e.env_id))
        if ro is None or (e.episode_id != ro["episode"] and e.request_id != ro["episode"]):
            return
        if e.type == event_t.EPISODE_START:
            self.keep(ro, -1, ch, e.encode())
        elif e.type == event_t.EPISODE_END and e.episode_id == ro["episode"]:
            self.keep(ro, 1 << 40, ch, e.encode())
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
            if "log" in ro and (rec["success"] or not self.args.record_success_only):
                self.write_log(ro)   # before the record: a record without its log is redone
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
        ro = self.running[(sim_id, env)] = {"key": key, "seed": seed, "episode": episode, "attempt": attempt,
                                            "where": (sim_id, env), "last_step": -1, "progress_t": time.time(),
                                            "start_t": time.time()}
        if self.args.record:
            ro["log"] = []
        if k > 0:  # queued behind the reset on the same socket: applied exactly at step k
            m = instruction_t()
            m.utime, m.sim_id, m.env_id, m.episode_id = now_us(), sim_id, env, episode
            m.text, m.apply_at_step, m.source = self.tasks[j], k, instruction_t.EVALUATOR
            self.bus.publish(INSTRUCTION, m)
            self.keep(ro, k, INSTRUCTION, m.encode())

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


def connect(args: Args, out: Path) -> Evaluator:
    """An evaluator on the bus that has found its sims (waits --discover-s)."""
    out.mkdir(parents=True, exist_ok=True)
    if args.record:
        os.makedirs(args.record, exist_ok=True)
    bus = Bus(args.lcm_url)
    ev = Evaluator(args, bus, [], out, 0)
    bus.subscribe(SIM_INFO, sim_info_t, ev.on_info)
    bus.subscribe(EVENT, event_t, ev.on_event)
    if args.record:
        bus.lc.subscribe(OBS, ev.on_obs_raw).set_queue_capacity(10000)
        bus.subscribe(ACTION, action_chunk_t, ev.on_action)
    t_end = time.time() + args.discover_s
    while time.time() < t_end or not ev.sims:
        bus.handle(0.1)
        if time.time() > t_end + 30 and not ev.sims:
            raise UserError("no sim daemon on the bus (start build/resteer-sim)")
    return ev


def run_rollouts(ev: Evaluator, keys: list) -> list[dict]:
    """Runs the rollouts of keys not finished yet (out/rollouts.jsonl); returns the records of keys."""
    done = read_records(ev.out / "rollouts.jsonl")
    ev.todo[:] = [key for key in keys if not ev.finished(key, done)]
    ev.total = len(keys)
    n_done, n0 = len(keys) - len(ev.todo), ev.n_new
    print(f"evaluate: {len(keys)} rollouts ({n_done} done), sims: {', '.join(ev.sims)}", file=sys.stderr)
    t0, shown = time.time(), -1
    while ev.todo or ev.running:
        ev.bus.handle(0.05)
        ev.tick()
        if ev.n_new != shown:
            shown = ev.n_new
            rate = (ev.n_new - n0) / max(time.time() - t0, 1e-9)
            print(f"\revaluate: {n_done + ev.n_new - n0}/{len(keys)} rollouts, {rate:.2f}/s, "
                  f"{sum(s['info'].n_envs for s in ev.sims.values())} envs", end="", file=sys.stderr)
    print(file=sys.stderr)
    records = read_records(ev.out / "rollouts.jsonl")
    return [records[key] for key in keys]


def main(args: Args) -> int:
    out = Path(args.out)
    ev = connect(args, out)
    cells_sha = None
    if args.cells:
        keys, ks, cells_sha = read_cells(args.cells, len(ev.tasks))
    else:
        keys, ks = grid(args, len(ev.tasks))
    config = {**asdict(args), "switch_steps": ks, "format_version": FORMAT_VERSION}
    if cells_sha:
        config["cells_sha256"] = cells_sha
    cfg_path = out / "config.json"
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        same = ("quick", "single_task", "steps", "repeats", "sources", "targets", "step_limit", "warmup_steps",
                "seed", "cells_sha256")
        if any(old.get(k) != config.get(k) for k in same):
            raise UserError(f"{out} holds an evaluation with other settings; use another --out")
    else:
        lcmlog.write_atomic(str(cfg_path), json.dumps(config, indent=1).encode())
    t0 = time.time()
    records = run_rollouts(ev, keys)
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
