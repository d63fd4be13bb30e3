"""Steerability evaluation: run task i, switch to task j at step k, count successes of j.

    build/resteer-sim --envs 8 --threads 2 &                      # any number of sims, any hosts
    .venv/bin/python tools/serve_policy.py --checkpoint ckpt/base &
    .venv/bin/python tools/evaluate.py --quick --out results/base   # markdown table on stdout

The protocol (the paper's, docs/evaluation.md): a fresh layout seeded from (source, target, k, repeat) in the
--layout-purpose namespace of tools/seeds.py (eval: disjoint from every training layout), 10
zero-action warm-up steps, up to 300 policy steps; at step k the instruction becomes
task j's and the sim drops its action queue; success = j's predicate holds at a step
> k (k = 0 is a plain task-j rollout). Every sim env on the bus is kept busy; each
finished rollout is appended to <out>/rollouts.jsonl at once, so re-running the same
command resumes. A sim that stops sending heartbeats has its rollouts redone
elsewhere; a rollout stalled while the policy answers others is closed and redone.
Never silent: no sim, a sim starting no episode, or no policy answering a sim's
observations for 10 s is said once on stderr (how to start what is missing), and the
evaluation waits on (--give-up-s S: exit 1 after S s of that); such waiting burns no
--max-attempts. Hostile or bad input changes no result: a REJECTED_INPUT counts against
a rollout only if it answers the rollout's own reset (request id) or switch, others are
"foreign rejections"; a heartbeat contradicting its sim's earlier ones (tasks, env count)
is warned about once and ignored; an EPISODE_END with impossible values is ignored;
observations and chunks of unknown sims, envs or episodes are not ours. The last stderr
line counts all of these and the bus's undecodable messages / handler errors.
Writes <out>/summary.json, heatmaps and a per-switch-step curve. Provenance (docs/evaluation.md): the
policy's announcement (RESTEER_POLICY_INFO: checkpoint, weights sha256, backend, noise scale, ...), the
sims' builds, the code commit and seed go into summary.json "provenance" and <out>/provenance.json; two
policies on the bus, or a resume into an --out of another policy, stop with an error.
--cells FILE runs exactly the rollouts listed there ([[source, target, k, repeat], ...])
instead of the grid. --record DIR writes each finished rollout's messages (sim info, its
events, observations, action chunks, the switch) as DIR/<key>.lcmlog.zst (record_name),
atomically and before its record, so a resumed run keeps them; a finished rollout whose
log is missing is run again (rollouts are deterministic per key). In-process use:
connect(args, out) once, then run_rollouts(ev, keys) per batch (tools/srbc.py).
--shard I/N runs every N-th rollout of the grid from the I-th into a normal, resumable --out (plus
<out>/shard.json); tools/merge_eval.py joins the N outputs into the summary an unsharded run gives
(docs/scale.md). summary.json's config holds the settings that determine the result; where the run was
deployed (--out, --lcm-url, --sims, timeouts, --record) is in config.json and run_stats.json.
--switch-mode finish: at step k the instruction becomes j's (the observations from k on carry it) but
the env first executes the actions still queued, and the policy infers under j's instruction when the
queue runs out (instruction2_t FINISH_CHUNK on RESTEER_INSTRUCTION2); drop, the default, sends what it
always sent (instruction_t: the queue is dropped, the paper's protocol). finish is part of the config.
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cli
import lcmlog
import seeds
import shards
import steer_scores
from cli import UserError
from eval_grid import (DEPLOYMENT, FORMAT_VERSION, QUICK_STEPS, RUNTIME, SHARD, check_seeds, grid,  # noqa: F401
                       read_cells, read_records, record_name, result_config, resume_config, write_shard)
from eval_provenance import (POLICY_GRACE_S, PROVENANCE, PROVENANCE_VERSION, check_same_policy, describe, policy_dict,
                             policy_identity, read_provenance, sim_entry, summary_provenance)
from simbus import (ACTION, EVENT, INSTRUCTION, INSTRUCTION2, OBS, POLICY_INFO, SIM_CMD, SIM_INFO, Bus, now_us,
                    peek_observation)

from resteer import action_chunk_t, event_t, instruction2_t, instruction_t, policy_info_t, sim_command_t, sim_info_t

WAIT_S = 10.0       # nothing answered this long: say what is missing (once per quiet spell)
MAX_ENVS = 4096     # a heartbeat announcing more envs is not believed
MAX_HEARD = 1000    # sim ids remembered from heartbeats (a flood of forged ids stays bounded)
@dataclass
class Args:
    out: str = "results/eval"    # output directory (rollouts.jsonl, summary.json, figures)
    quick: bool = False          # small grid: k in {0, 20, 40, 60, 80}, 1 repeat
    single_task: int = 0         # instead of the grid: this many plain rollouts (k = 0) per target task
    switch_steps: str = "0:100:5"  # switch steps k as start:stop:stride
    repeats: int = 10            # rollouts per (source, target, k)
    sources: str = "all"         # comma list of source task indices, or "all"
    targets: str = "all"         # comma list of target task indices, or "all"
    step_limit: int = 300        # policy steps per rollout
    warmup_steps: int = 10       # zero-action steps after reset
    seed: int = 0                # layout seeds are derived from (layout purpose, seed, source, target, k, repeat)
    layout_purpose: str = "eval"  # layout seed namespace (tools/seeds.py): eval, or srbc (tools/srbc.py's training rollouts)
    lcm_url: str = ""            # LCM provider ("" = LCM default)
    sims: str = ""               # comma list of sim ids to use ("" = every sim on the bus)
    sim_timeout_s: float = 5.0   # a sim silent this long is dead: its rollouts are redone
    stall_timeout_s: float = 60.0  # a rollout without progress this long is closed and redone
    discover_s: float = 3.0      # wait this long for sims before starting
    give_up_s: float = 0.0       # exit with an error after this long with nothing answering (no sim, or no policy; 0 = wait forever)
    max_attempts: int = 5        # give up on a rollout after this many failed attempts
    cells: str = ""              # JSON file [[source, target, k, repeat], ...]: run these rollouts instead of the grid
    record: str = ""             # directory: each finished rollout's messages as <key>.lcmlog.zst
    record_success_only: bool = False  # with --record: record only successful rollouts
    shard: str = ""              # I/N: run only every N-th rollout of the grid from the I-th (tools/shards.py); merge the N outputs with tools/merge_eval.py
    switch_mode: str = "drop"  # drop: the env drops its queued chunk at the switch (the paper's protocol); finish: it finishes the chunk first

    def check(self) -> None:
        """Parse-time checks (task indices again against the sims' count in grid())."""
        cli.out_dir("--out", self.out)
        cli.in_range("--single-task", self.single_task, 0, 100)   # the layout seed needs repeat < 100
        cli.in_range("--repeats", self.repeats, 1, 100)
        cli.positive("--step-limit", self.step_limit)
        cli.nonneg("--warmup-steps", self.warmup_steps)
        cli.in_range("--seed", self.seed, 0, seeds.MAX_ROLLOUT_SEED)   # inside the layout namespace
        cli.choice("--layout-purpose", self.layout_purpose, seeds.ROLLOUT_PURPOSES)
        ks = QUICK_STEPS if self.quick else cli.slice_steps("--switch-steps", self.switch_steps, below=seeds.MAX_K)
        if not (self.single_task or self.cells) and ks[-1] >= self.step_limit:
            raise UserError(f"switch step {ks[-1]} is not below --step-limit {self.step_limit}")
        cli.task_list("--sources", self.sources)
        cli.task_list("--targets", self.targets)
        if self.sims and not all(self.sims.split(",")):
            raise UserError(f"--sims {self.sims!r}: want a comma list of sim ids")
        for name in ("sim_timeout_s", "stall_timeout_s", "max_attempts"):
            cli.positive("--" + name.replace("_", "-"), getattr(self, name))
        cli.nonneg("--discover-s", self.discover_s)
        cli.nonneg("--give-up-s", self.give_up_s)
        if self.cells:
            cli.in_file("--cells", self.cells)
        if self.record:
            cli.out_dir("--record", self.record)
        shards.parse("--shard", self.shard)
        cli.choice("--switch-mode", self.switch_mode, ("drop", "finish"))


def protocol(args) -> str:
    """quick, single_task, full (the default grid) or custom (--cells, or other grid settings)."""
    if args.cells or args.switch_mode != "drop":   # finish: not the paper's switch
        return "custom"
    if args.single_task:
        return "single_task"
    if args.quick:
        return "quick"
    dflt = Args()
    grid_fields = ("switch_steps", "steps", "repeats", "sources", "targets", "step_limit", "warmup_steps")
    same = all(getattr(args, f) == getattr(dflt, f) for f in grid_fields if hasattr(dflt, f))
    return "full" if same else "custom"


class Evaluator:
    def __init__(self, args: Args, bus: Bus, todo: list, out: Path, total: int):
        self.args, self.bus, self.todo, self.total = args, bus, todo, total
        self.records_f = open(out / "rollouts.jsonl", "ab")
        self.sims: dict = {}        # sim_id -> {"info": sim_info_t, "seen": t}
        self.heard: set = set()     # every sim id heard on the bus (used or not; at most MAX_HEARD)
        self.candidates: dict = {}  # sim id -> {announcement: heartbeats} until one repeats (bounded)
        self.running: dict = {}     # (sim, env) -> rollout dict
        self.attempts: dict = {}
        self.tasks: list[str] = []    # instructions, by task index
        self.names: list[str] = []    # short task names, by task index
        self.n_new = 0
        self.redone = 0
        self.out = out
        self.seq = 0                # arrival counter of recorded messages (a stable sort key)
        self.tries: dict = {}       # key -> rollouts started (counted attempts or not): the episode id
        self.foreign = 0            # REJECTED_INPUT events answering other senders' messages (ignored)
        self.ignored_infos = 0      # heartbeats contradicting their sim's earlier ones (ignored)
        self.ignored_events = 0     # EPISODE_END events with impossible values (ignored)
        self.warned: set = set()    # (what, sim) warned about once
        self.answered_t = time.time()   # when a policy last answered one of our rollouts (any sim)
        self.t_run = time.time()    # start of the current run_rollouts (or connect)
        self.no_sim_t = None        # since when no usable sim is on the bus
        self.said: dict = {}        # waiting line -> the quiet spell it was said for
        self.policy = None          # the answering policy's announcement (policy_dict), once heard
        self.first_answer_t = None  # when a policy first answered one of our rollouts
        self.prov_path = out / PROVENANCE
        self.recorded = read_provenance(self.prov_path)   # what out/ was started with (resume check)
        self.sim_prov: dict = dict(self.recorded.get("sims") or {})   # sim id -> {sim_id, version, scene}

    def on_info(self, ch, s) -> None:
        if len(self.heard) < MAX_HEARD:
            self.heard.add(s.sim_id)
        if self.args.sims and s.sim_id not in self.args.sims.split(","):
            return
        if s.sim_id not in self.sims and not self.repeated(s):
            return
        why = self.contradicts(s)
        if why:
            self.ignored_infos += 1
            self.warn_once((why, s.sim_id), f"sim {s.sim_id} {why}")   # once: a forged heartbeat repeats
            return
        if not self.tasks:
            self.tasks, self.names = list(s.task_instructions), list(s.task_names)
        now = time.time()
        if self.sim_prov.get(s.sim_id) != sim_entry(s) and len(self.sim_prov) < MAX_HEARD:   # provenance: sim builds
            self.sim_prov[s.sim_id] = sim_entry(s)
            self.save_provenance()
        sim = self.sims.setdefault(s.sim_id, {"seen": now, "progress": {}, "answered_t": now})
        sim["info"], sim["seen"] = s, now
        for env in range(s.n_envs):  # progress of our rollouts (heartbeat env_step)
            ro = self.running.get((s.sim_id, env))
            if not ro:
                continue
            if s.env_episode_id[env] == ro["episode"]:
                ro["started"] = True
                if s.env_step[env] != ro["last_step"]:
                    ro["last_step"], ro["progress_t"] = s.env_step[env], now
                    if s.env_step[env] > 0:   # steps past 0 were driven by a policy's chunks
                        self.answered(ro, now)
            elif now - ro["start_t"] > 2 * self.args.sim_timeout_s:
                self.retry(ro, f"{s.sim_id}/{env} is not running it (sim restarted?)", counted=ro.get("started", False))

    def warn_once(self, key, text: str) -> None:
        """One stderr warning per key (hostile senders repeat themselves)."""
        if key not in self.warned:
            self.warned.add(key)
            print(f"\nwarning: {text}", file=sys.stderr)

    def repeated(self, s) -> bool:
        """A new sim is adopted on the second identical announcement (scene, tasks, envs, action
        space): a real sim repeats its heartbeat every second, a forged one that names a sim before
        the sim's own first heartbeat arrives would have to repeat itself exactly."""
        sig = (s.scene, tuple(s.task_instructions), tuple(s.task_names), s.n_envs, s.action_space)
        seen = self.candidates.setdefault(s.sim_id, {}) if len(self.candidates) < MAX_HEARD else {}
        now = time.time()
        for old in [k for k, t in seen.items() if now - t > 3.0]:  # a real sim repeats within ~1 s
            del seen[old]
        if sig not in seen:
            if len(seen) >= 256:  # bounded under a flood of forged announcements
                del seen[next(iter(seen))]
            seen[sig] = now
            return False
        self.candidates.pop(s.sim_id, None)
        return True

    def contradicts(self, s) -> str:
        """Why heartbeat s is not used ("" = it is): its sim announced other tasks or another env
        count before (a forged heartbeat with a real sim's id, or two processes with one id), it runs
        other tasks than the evaluation, or it announces an impossible env count."""
        if not 0 <= s.n_envs <= MAX_ENVS:
            return f"announces {s.n_envs} envs; its heartbeats are ignored"
        known = self.sims.get(s.sim_id)
        if known is not None:
            k = known["info"]
            if (list(s.task_instructions), list(s.task_names), s.n_envs) != \
                    (list(k.task_instructions), list(k.task_names), k.n_envs):
                return ("sent a heartbeat contradicting its earlier ones (other tasks or env count: forged, or "
                        "another process with its id?); such heartbeats are ignored, the sim is kept")
        elif self.tasks and list(s.task_instructions) != self.tasks:
            return "has other tasks; not used"
        return ""

    def on_policy_info(self, ch, m) -> None:
        """A policy's announcement: adopted if it is the first (and matches what out/ was started with),
        an error if another policy answers on the same bus (its chunks would mix into the records)."""
        p = policy_dict(m)
        if self.policy is None:
            check_same_policy(self.recorded.get("policy"), p, f"{self.out} holds rollouts of")
            self.policy = p
            self.save_provenance()
        elif policy_identity(p) != policy_identity(self.policy):
            raise UserError(f"two policies answer on the bus: {describe(self.policy)} and {describe(p)} "
                            f"(policy ids {self.policy['policy_id']!r}, {p['policy_id']!r}); their chunks would mix "
                            "in one evaluation: stop one of them")

    def provenance(self) -> dict:
        """<out>/provenance.json: the policy (announced now, else recorded), every sim used, the code."""
        return {"format": "resteer-eval-provenance", "format_version": PROVENANCE_VERSION,
                "policy": self.policy or self.recorded.get("policy"),
                "sims": dict(sorted(self.sim_prov.items())), "evaluator_commit": cli.code_commit(),
                "seed": self.args.seed, "protocol": protocol(self.args)}

    def save_provenance(self) -> None:
        lcmlog.write_atomic(str(self.prov_path), json.dumps(self.provenance(), indent=1).encode())

    def may_start(self, now: float) -> bool:
        """Resuming an out/ with a recorded policy: start rollouts once the policy on the bus has been
        checked against it (or POLICY_GRACE_S passed without an announcement), so a different policy is
        refused before it adds a record."""
        return self.policy is not None or not self.recorded.get("policy") or now - self.t_run >= POLICY_GRACE_S

    def warn_anonymous(self, now: float, grace: float = POLICY_GRACE_S) -> None:
        """Once: rollouts are answered but no policy has announced itself within POLICY_GRACE_S."""
        if self.policy is None and self.first_answer_t is not None and now - self.first_answer_t >= grace \
                and "anonymous" not in self.warned:
            self.warned.add("anonymous")
            print("\nwarning: no policy announces itself: results cannot be traced to a checkpoint (nothing on "
                  "RESTEER_POLICY_INFO; provenance records policy null)", file=sys.stderr)

    def answered(self, ro, now: float) -> None:
        """A policy moved rollout ro on (a step past 0, or its end)."""
        if self.first_answer_t is None:
            self.first_answer_t = now
        ro["answered"] = True
        self.answered_t = now
        sim = self.sims.get(ro["where"][0])
        if sim is not None:
            sim["answered_t"] = now

    def keep(self, ro, order: int, channel: str, data: bytes) -> None:
        """Buffer one message of a recorded rollout; written sorted by (order, arrival)."""
        if ro is not None and "log" in ro:
            self.seq += 1
            ro["log"].append((order, self.seq, now_us(), channel, data))

    def on_obs_raw(self, ch, data: bytes) -> None:
        sim_id, env, episode, step = peek_observation(data)[:4]   # BadMessage: counted by the bus
        ro = self.running.get((sim_id, env))   # unknown sim / env / episode, impossible step: not ours
        if ro is not None and ro["episode"] == episode and 0 <= step <= self.args.step_limit:
            self.keep(ro, step, ch, data)

    def on_action(self, ch, a) -> None:
        ro = self.running.get((a.sim_id, a.env_id))
        if ro is not None and ro["episode"] == a.episode_id and 0 <= a.obs_step <= self.args.step_limit:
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

    def own_rejection(self, ro, e) -> bool:
        """Whether REJECTED_INPUT event e answers rollout ro's own messages: its RESET (request id =
        episode id) or its switch (the sim names the episode, or the step k already passed)."""
        if e.request_id == ro["episode"]:
            return True
        k, ch = ro["key"][2], INSTRUCTION if self.args.switch_mode == "drop" else INSTRUCTION2
        return k > 0 and e.request_id == -1 and (
            e.message == f"{ch}: episode {ro['episode']} is not running"
            or e.message.startswith(f"{ch}: apply_at_step {k} already passed"))

    def impossible_end(self, e, after: int = 0) -> str:
        """What is impossible about EPISODE_END e ("" = nothing): values no sim sends (first
        successes are steps after the instruction's step `after`, at most the last step)."""
        fs = list(e.first_success_step)
        if e.n_tasks != len(self.tasks) or len(fs) != len(self.tasks):
            return f"{e.n_tasks} tasks, not {len(self.tasks)}"
        if not 0 <= e.step <= self.args.step_limit:
            return f"step {e.step} outside [0, {self.args.step_limit}]"
        if e.end_reason not in (event_t.END_STEP_LIMIT, event_t.END_SUCCESS, event_t.END_CLOSED, event_t.END_ERROR):
            return f"end reason {e.end_reason}"
        if any(not (x == -1 or after < x <= e.step) for x in fs):
            return f"first success steps {fs} outside ({after}, {e.step}]"
        t = self.tasks.index(e.instruction) if e.instruction in self.tasks else -1
        if bool(e.success) != (t >= 0 and fs[t] >= 0) or e.success_step != (fs[t] if t >= 0 else -1):
            return f"success {bool(e.success)} at step {e.success_step}, first successes {fs}"
        return ""

    def on_event(self, ch, e) -> None:
        ro = self.running.get((e.sim_id, e.env_id))
        if e.type == event_t.REJECTED_INPUT:
            if ro is not None and self.own_rejection(ro, e):
                return self.retry(ro, f"{e.sim_id}/{e.env_id}: {e.message}")
            if e.sim_id in self.sims:   # another sender's bad message: not this evaluation's business
                self.foreign += 1
                self.warn_once(("foreign", e.sim_id), f"sim {e.sim_id} rejected another sender's message "
                               f"({e.message}); such rejections are ignored (counted as foreign rejections)")
            return
        if e.type == event_t.ERROR and e.sim_id not in self.sims:   # a policy's error about one of our envs
            for ro in self.running.values():
                if ro["episode"] == e.episode_id and ro["where"][1] == e.env_id:
                    ro["answered"] = True   # it did answer (with an error): a stall is then a failed attempt
            return
        if ro is None or (e.episode_id != ro["episode"] and e.request_id != ro["episode"]):
            return
        if e.type == event_t.EPISODE_START:
            if e.episode_id == ro["episode"]:
                ro["started"] = True
            self.keep(ro, -1, ch, e.encode())
        if e.type == event_t.ERROR:
            if e.episode_id == ro["episode"]:   # the sim failed in this rollout's own episode
                self.retry(ro, f"{e.sim_id}/{e.env_id}: {e.message}")
        elif e.type == event_t.EPISODE_END and e.episode_id == ro["episode"]:
            i, j, k, r = ro["key"]
            switched = e.instruction == self.tasks[j]
            ended = e.end_reason in (event_t.END_STEP_LIMIT, event_t.END_SUCCESS)
            # a same-task cell (i == j) may end on success before k (the switch to the same task never came)
            why = self.impossible_end(e, k if switched and ended and i != j else 0)
            if why:   # forged or corrupt: ignored; the sim's own end of the episode is still to come
                self.ignored_events += 1
                self.warn_once(("end", e.sim_id), f"ignoring an impossible EPISODE_END for {e.sim_id}/{e.env_id} "
                               f"({why}); further ones are only counted")
                return
            if not ended or not switched:
                return self.retry(ro, f"{e.sim_id}/{e.env_id}: episode ended without the switch"
                                  if e.end_reason != event_t.END_ERROR else f"{e.sim_id}/{e.env_id}: {e.message}")
            self.keep(ro, 1 << 40, ch, e.encode())
            self.answered(ro, time.time())
            rec = {"source": i, "target": j, "k": k, "repeat": r, "seed": ro["seed"],
                   "layout_purpose": self.args.layout_purpose, "success": bool(e.success),
                   "success_step": e.success_step, "steps": e.step, "end_reason": int(e.end_reason),
                   "first_success_step": list(e.first_success_step), "sim_id": e.sim_id, "env_id": e.env_id,
                   "attempt": ro["attempt"]}
            try:   # a full disk stops the run on purpose (UserError passes the bus's guard)
                if "log" in ro and (rec["success"] or not self.args.record_success_only):
                    self.write_log(ro)   # before the record: a record without its log is redone
                self.records_f.write((json.dumps(rec) + "\n").encode())
                self.records_f.flush()
                os.fsync(self.records_f.fileno())
            except OSError as err:
                raise UserError(f"cannot write the record of rollout {ro['key']}: {err}") from None
            del self.running[(e.sim_id, e.env_id)]
            self.n_new += 1

    def retry(self, ro, why: str, counted: bool = True) -> None:
        """Put ro back in the queue; counted: a failed attempt (--max-attempts), not counted when the
        rollout never got an answer (nothing started it, or no policy ever answered it)."""
        self.running.pop(ro["where"], None)
        if counted:
            n = self.attempts.get(ro["key"], 0) + 1
            self.attempts[ro["key"]] = n
            if n >= self.args.max_attempts:
                raise UserError(f"rollout {ro['key']} failed {n} times; last: {why}")
        print(f"\nwarning: redoing rollout {ro['key']}: {why}" + ("" if counted else " (not a failed attempt)"),
              file=sys.stderr)
        self.todo.insert(0, ro["key"])
        self.redone += 1

    def start(self, sim_id: str, env: int, key: tuple) -> None:
        i, j, k, r = key
        seed = seeds.rollout(self.args.layout_purpose, self.args.seed, i, j, k, r)   # the one formula
        attempt = self.attempts.get(key, 0)
        episode = seed * 16 + self.tries.get(key, 0) % 16   # a new id per start: late events of the last one are not ours
        self.tries[key] = self.tries.get(key, 0) + 1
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
            drop = self.args.switch_mode == "drop"   # finish: the queued actions run on after k
            m, ch = (instruction_t(), INSTRUCTION) if drop else (instruction2_t(), INSTRUCTION2)
            m.utime, m.sim_id, m.env_id, m.episode_id = now_us(), sim_id, env, episode
            m.text, m.apply_at_step, m.source = self.tasks[j], k, instruction_t.EVALUATOR
            if not drop:
                m.queue_at_switch = instruction2_t.FINISH_CHUNK
            self.bus.publish(ch, m)
            self.keep(ro, k, ch, m.encode())

    def tick(self) -> None:
        now = time.time()
        for sim_id, sim in list(self.sims.items()):
            if now - sim["seen"] > self.args.sim_timeout_s:
                print(f"\nwarning: sim {sim_id} silent for {now - sim['seen']:.0f} s; redoing its rollouts",
                      file=sys.stderr)
                for ro in [ro for w, ro in self.running.items() if w[0] == sim_id]:
                    self.retry(ro, f"sim {sim_id} is gone", counted=ro.get("started", False))
                del self.sims[sim_id]
                continue
            for env in range(sim["info"].n_envs):
                ro = self.running.get((sim_id, env))
                # stalled while a policy answers other rollouts: this one's own problem (a lost message, the
                # policy failing on it); while nothing answers anyone it just waits (watch() says what is
                # missing; the sim re-publishes waiting observations, so a policy started later picks it up)
                if ro and now - ro["progress_t"] > self.args.stall_timeout_s and \
                        self.answered_t > ro["progress_t"] and now - self.answered_t < WAIT_S:
                    self.close(sim_id, env)
                    self.retry(ro, f"{sim_id}/{env}: no progress for {self.args.stall_timeout_s:.0f} s",
                               counted=ro.get("answered", False))
                elif ro is None and self.todo and self.may_start(now):
                    self.start(sim_id, env, self.todo.pop(0))

    def close(self, sim_id: str, env: int) -> None:
        c = sim_command_t()
        c.utime, c.sim_id, c.env_id, c.request_id, c.command = now_us(), sim_id, env, -1, sim_command_t.CLOSE
        self.bus.publish(SIM_CMD, c)

    def how(self, what: str) -> str:
        url = f" --lcm-url '{self.args.lcm_url}'" if self.args.lcm_url else ""
        if what == "policy":
            return f"start one: .venv/bin/python tools/serve_policy.py --checkpoint ckpt/base/policy{url}"
        return f"start one: build/resteer-sim --envs 8 --threads 2{url}"

    def waiting(self, what: str, how: str, since: float, now: float) -> None:
        """One stderr line once `what` has lasted WAIT_S (once per quiet spell); one error
        (UserError) once it has lasted --give-up-s with nothing answering on any sim either."""
        quiet = now - max(since, self.answered_t)
        if self.args.give_up_s > 0 and quiet > self.args.give_up_s:
            raise UserError(f"{what} for {quiet:.0f} s (--give-up-s {self.args.give_up_s:g}); {how}")
        if now - since >= WAIT_S and self.said.get(what) != since:
            self.said[what] = since
            print(f"\nwaiting: {what} for {now - since:.0f} s — {how}", file=sys.stderr, flush=True)

    def watch(self) -> None:
        """Never wait silently: no sim on the bus, a sim that starts no episode, or no policy
        answering a sim's observations, for WAIT_S, is said on stderr (and ends the run after
        --give-up-s)."""
        now = time.time()
        if not any(sim["info"].n_envs for sim in self.sims.values()):
            self.no_sim_t = self.no_sim_t or now
            return self.waiting("no sim on the bus", self.how("sim"), max(self.no_sim_t, self.t_run), now)
        self.no_sim_t = None
        for sim_id, sim in self.sims.items():
            ros = [ro for w, ro in self.running.items() if w[0] == sim_id]
            if not ros:
                continue
            since = max(sim["answered_t"], self.t_run)
            if any(ro.get("started") for ro in ros):
                self.waiting(f"no policy answers observations of sim {sim_id}", self.how("policy"), since, now)
            else:
                self.waiting(f"sim {sim_id} starts none of the episodes it was sent",
                             "is it stuck, or busy with another client? restart it (build/resteer-sim --help)",
                             since, now)


def connect(args: Args, out: Path) -> Evaluator:
    """An evaluator on the bus that has found its sims (waits --discover-s)."""
    out.mkdir(parents=True, exist_ok=True)
    if args.record:
        os.makedirs(args.record, exist_ok=True)
    bus = Bus(args.lcm_url)
    ev = Evaluator(args, bus, [], out, 0)
    bus.subscribe(SIM_INFO, sim_info_t, ev.on_info)
    bus.subscribe(EVENT, event_t, ev.on_event)
    bus.subscribe(POLICY_INFO, policy_info_t, ev.on_policy_info)
    if args.record:
        bus.subscribe_raw(OBS, ev.on_obs_raw)
        bus.subscribe(ACTION, action_chunk_t, ev.on_action)
    t_end = time.time() + args.discover_s
    # past --discover-s: wait on while the bus is silent, or briefly for a heard sim's second heartbeat
    first_heard = None
    while (time.time() < t_end or not ev.heard
           or (not ev.sims and ev.candidates and time.time() < (first_heard or time.time()) + 3)):
        bus.handle(0.1)
        if ev.heard and first_heard is None:
            first_heard = time.time()
        if not ev.heard:   # say so after WAIT_S, wait on (or give up after --give-up-s)
            ev.waiting("no sim on the bus", ev.how("sim"), t_end - args.discover_s, time.time())
    missing = [s for s in args.sims.split(",") if s and s not in ev.heard]
    if missing:   # a sim id that never appeared: a typo, or it is not on this bus
        raise UserError(f"--sims {','.join(missing)}: no such sim on the bus after {args.discover_s:g} s "
                        f"(seen: {', '.join(sorted(ev.heard))})")
    if not ev.sims:
        raise UserError(f"no usable sim among {', '.join(sorted(ev.heard))} (see the warnings)")
    return ev


def run_rollouts(ev: Evaluator, keys: list) -> list[dict]:
    """Runs the rollouts of keys not finished yet (out/rollouts.jsonl); returns the records of keys."""
    done = read_records(ev.out / "rollouts.jsonl")
    check_seeds(ev.args, done, ev.out)
    ev.todo[:] = [key for key in keys if not ev.finished(key, done)]
    ev.total = len(keys)
    n_done, n0 = len(keys) - len(ev.todo), ev.n_new
    print(f"evaluate: {len(keys)} rollouts ({n_done} done), sims: {', '.join(ev.sims)}", file=sys.stderr)
    t0, shown, redone0 = time.time(), -1, ev.redone
    prog = cli.Progress()
    ev.t_run = t0
    while ev.todo or ev.running:
        ev.bus.handle(0.05)
        ev.tick()
        ev.watch()
        ev.warn_anonymous(time.time())
        if ev.n_new != shown:
            shown = ev.n_new
            rate = (ev.n_new - n0) / max(time.time() - t0, 1e-9)
            prog(f"evaluate: {n_done + ev.n_new - n0}/{len(keys)} rollouts, {rate:.2f}/s, "
                 f"{sum(s['info'].n_envs for s in ev.sims.values())} envs")
    prog.done()
    ev.warn_anonymous(time.time(), grace=0)   # a short run: said at its end
    print(f"evaluate: {ev.n_new - n0} new rollouts, {ev.redone - redone0} redone; ignored: {ev.foreign} foreign "
          f"rejections, {ev.ignored_infos} contradicting heartbeats, {ev.ignored_events} impossible events; "
          f"{ev.bus.error_counts()}", file=sys.stderr)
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
    config = result_config(args, ks, cells_sha)
    deployment = {k: getattr(args, k) for k in DEPLOYMENT}
    resume_config(out, {**config, **deployment})
    if args.shard:
        write_shard(out, args.shard, keys, ev)
        keys = shards.take(keys, args.shard)
    ev.save_provenance()   # at the start: a resume into out/ checks its policy against this record
    t0 = time.time()
    records = run_rollouts(ev, keys)
    summary = steer_scores.summarize(records, ev.names, ks, config)
    summary["task_instructions"] = ev.tasks
    summary["provenance"] = summary_provenance(ev.provenance(), records)   # no timestamps, no sim ids: stable across runs
    lcmlog.write_atomic(str(out / "summary.json"), json.dumps(summary, indent=1).encode())
    stats = {"wall_s": time.time() - t0, "new_rollouts": ev.n_new, "redone_rollouts": ev.redone,
             "sims": {k: v["info"].n_envs for k, v in ev.sims.items()}, "foreign_rejections": ev.foreign,
             "ignored_heartbeats": ev.ignored_infos, "ignored_events": ev.ignored_events,
             "decode_errors": ev.bus.decode_errors, "handler_errors": ev.bus.handler_errors,
             "sim_builds": ev.provenance()["sims"], "sims_heard": sorted(ev.heard),
             "deployment": deployment}
    lcmlog.write_atomic(str(out / "run_stats.json"), json.dumps(stats, indent=1).encode())
    steer_scores.plots(summary, str(out))
    print(steer_scores.markdown(summary))
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
