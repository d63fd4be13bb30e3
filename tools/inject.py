"""Instruction injector: switch the instruction of running envs now, at a step, on a schedule, or by hand.

    build/resteer-sim --envs 2 & .venv/bin/python tools/expert.py &    # envs running episodes
    .venv/bin/python tools/inject.py "put the bowl on the plate"         # every env of every sim, now
    .venv/bin/python tools/inject.py "turn on the stove" --sim-id lab-sim-1 --env 0 --at-step 40
    .venv/bin/python tools/inject.py --schedule chain.json --env 0      # a chained long-horizon sequence
    .venv/bin/python tools/inject.py --interactive --env 0              # a person types (works in tmux)

Instructions are checked against the sims' RESTEER_SIM_INFO heartbeats (task_instructions); a task
name (`turn_on_stove`) or number (`9`) stands for its instruction. An unknown one is refused with the
known list (one `error:` line, exit 1) before anything is published, and so is a target with no running
episode (the error says how to start one). Now prints one JSON line per env that applied it within
--confirm-s; --at-step K waits until step K (or the episode's end, or --timeout-s) and prints the line
when the switch is applied. A switch the sim rejects, or that no env applied, exits 1.

--schedule FILE, a JSON list fired in order for each followed env (--env N: that env, waiting for an
episode if none runs; else every env running one now), bound to that episode:
    [{"instruction": "open the middle drawer of the cabinet"},             # no trigger: at once
     {"instruction": "turn on the stove", "when": "open_middle_drawer"},  # predicate trigger
     {"instruction": "put the bowl on the plate", "at_step": 250}]        # step trigger
  "at_step": k is sent (apply_at_step = k) once the previous entry is in force; the sim switches
  exactly at k (a step already passed then is an error). "when": a task name or instruction fires
  "now" at the first observation, after the previous switch, whose first_success_step for that task
  is set (the protocol's "held at a step > the switch"). It lands at that step s (s re-published
  under the new instruction, queue empty) if it reaches the sim before step s+1 runs: always in
  real-time mode (one control period of slack); in lock-step it races the policy's chunk for s
  (the expert here: 34 of 36 runs at s, 2 at s+1, once s+2 under load). stdout: one JSON line per
  applied entry (entry, sim_id, env, step applied, trigger_step = at_step or where the predicate
  first held, instruction). Exit 0 when every chain is done, 1 if one failed.

--interactive: type an instruction (or its number), Enter applies it now to the targets. A status
line for the followed env (--env, default 0, of the first sim: step, instruction, since when) is
redrawn from its observations; switches and episode starts/ends print above it as the history.
`list`, `history`, `quit` (or ^D). Plain line input: works over ssh and under tmux.

--switch-mode drop|finish (every way above): what the env does with the actions still queued at the
switch. drop (the default) sends instruction_t on RESTEER_INSTRUCTION, as always: the queue is dropped
and the observation of the switch step asks the policy for a chunk under the new instruction. finish
sends instruction2_t (queue_at_switch = FINISH_CHUNK) on RESTEER_INSTRUCTION2: the observations from
the switch step on carry the new instruction, but the env first executes the queued actions; the
policy is asked for a new chunk only when the queue runs out (LeRobot-style live instruction edits).
The applied step printed is the switch step either way (docs/messages.md, "The switch protocol").

--auth-key FILE (tools/auth.py, docs/deploy.md "Threat model and authentication"): instructions are
signed (RESTEER_SIGNED_INSTRUCTION), and only signed heartbeats, observations and events are
believed; plain, replayed or badly signed ones are refused and counted (stderr). The signed robot
path carries instruction_t only, so --switch-mode finish is refused with --auth-key.
"""
from __future__ import annotations

import codecs
import json
import os
import select
import shutil
import sys
import termios
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path

import cli
from cli import UserError
from simbus import EVENT, INSTRUCTION, INSTRUCTION2, OBS, SIM_INFO, Bus, now_us
from auth import AuthBus, open_bus, signed_channel

from resteer import event_t, instruction2_t, instruction_t, observation_t, sim_info_t

RUNNING = (sim_info_t.ENV_WARMUP, sim_info_t.ENV_RUNNING)
SWITCH_MODES = ("drop", "finish")   # --switch-mode: instruction_t (queue dropped) / instruction2_t FINISH_CHUNK


@dataclass
class Args:
    instruction: str = field(default="", metadata={"nargs": "?"})  # instruction to apply (text, task name or number)
    lcm_url: str = ""          # LCM provider ("" = LCM default)
    sim_id: str = ""           # target sim ("" = every sim on the bus)
    env: int = -1              # target env (-1 = every env); --interactive follows it (default 0)
    at_step: int = -1          # apply at this step of the running episode (-1 = now)
    schedule: str = ""         # JSON schedule file (format in the module docstring)
    interactive: bool = False  # read instructions typed by a person while the robot runs
    wait_s: float = 5.0        # how long to wait for a sim's heartbeat
    listen_s: float = 1.1      # every sim: collect heartbeats this long after the first (they come at 1 Hz)
    confirm_s: float = 0.5     # now / --at-step: wait this long for the sims' applied / rejected events
    timeout_s: float = 0.0     # --schedule, --at-step: give up after this many seconds (0 = never; --at-step: until the episode ends)
    auth_key: str = ""         # shared key file (chmod 600): sign instructions, believe only signed heartbeats, observations, events ("" = no authentication; docs/deploy.md)
    switch_mode: str = "drop"  # drop: the env drops its queued actions at the switch (instruction_t); finish: it executes them first (instruction2_t)

    def check(self) -> None:
        if bool(self.instruction) + bool(self.schedule) + self.interactive != 1:
            raise UserError("give exactly one of: an instruction, --schedule FILE, --interactive")
        if self.at_step < -1 or self.env < -1:
            raise UserError(f"--at-step and --env must be >= 0 (or -1), got {self.at_step} and {self.env}")
        cli.positive("--wait-s", self.wait_s)
        cli.nonneg("--listen-s", self.listen_s)
        cli.nonneg("--confirm-s", self.confirm_s)
        cli.nonneg("--timeout-s", self.timeout_s)
        if self.schedule:
            cli.in_file("--schedule", self.schedule)
        cli.choice("--switch-mode", self.switch_mode, SWITCH_MODES)
        if self.switch_mode == "finish" and self.auth_key:
            raise UserError("--switch-mode finish sends instruction2_t, which the signed robot path does not carry "
                            "(robot_bridge.py takes instruction_t only): use --switch-mode drop with --auth-key")


def discover(bus: Bus, args: Args) -> dict:
    """sim_id -> sim_info_t of the target sims, from their heartbeats."""
    sims: dict = {}
    sub = bus.subscribe(SIM_INFO, sim_info_t, lambda ch, m: (not args.sim_id or m.sim_id == args.sim_id)
                        and sims.setdefault(m.sim_id, m))
    signed = []   # without a key: signed heartbeats we cannot use (a bridge with --auth-key), for the hint
    hint = None if isinstance(bus, AuthBus) else bus.lc.subscribe(signed_channel(SIM_INFO), lambda ch, d: signed.append(ch))
    t0, first = time.time(), None
    while not (args.sim_id and sims) and not (first and time.time() - first >= args.listen_s):
        if first is None and sims:
            first = time.time()
        if not sims and time.time() - t0 > args.wait_s:
            why = ("; only signed heartbeats were heard: pass --auth-key with the bridge's key" if signed else
                   f"; {bus.verifier.refused} heartbeats refused (no --auth-key there, or another key)"
                   if isinstance(bus, AuthBus) and bus.verifier.refused else "")
            raise UserError(f"no sim{' ' + args.sim_id if args.sim_id else ''} on the bus within {args.wait_s} s{why}")
        bus.handle(0.05)
    bus.lc.unsubscribe(sub)
    if hint is not None:
        bus.lc.unsubscribe(hint)
    for info in sims.values():
        if args.env >= info.n_envs:
            raise UserError(f"sim {info.sim_id} has envs 0-{info.n_envs - 1}, not {args.env}")
    return sims


def resolve(text: str, info) -> int:
    """Task index of an instruction, task name or task number for this sim; -1 if unknown."""
    t = " ".join(text.split()).lower()
    if t.isdigit():
        return int(t) if int(t) < info.n_tasks else -1
    for i, (name, ins) in enumerate(zip(info.task_names, info.task_instructions)):
        if t in (name.lower(), ins.lower()):
            return i
    return -1


def known(sims: dict) -> str:
    infos = list(sims.values())
    lines = [f"{i} {ins!r}" for i, ins in enumerate(infos[0].task_instructions)]
    extra = sorted({s for i in infos[1:] for s in i.task_instructions} - set(infos[0].task_instructions))
    return "; ".join(lines + [repr(s) for s in extra])


def targets_for(text: str, sims: dict) -> dict:
    """sim_id -> that sim's instruction for text; refuses (UserError) if no target sim knows it."""
    out = {sid: info.task_instructions[i] for sid, info in sims.items() if (i := resolve(text, info)) >= 0}
    if not out:
        raise UserError(f"unknown instruction {text!r}; known: {known(sims)}")
    for sid in sims.keys() - out.keys():
        print(f"warning: sim {sid} (scene {sims[sid].scene}) does not know {text!r}; not sent there", file=sys.stderr)
    return out


def publish(bus: Bus, sim_id: str, env: int, text: str, at_step: int = -1, episode: int = -1,
            source: int = instruction_t.OPERATOR, mode: str = "drop") -> None:
    """mode drop: instruction_t on INSTRUCTION (the sim drops the queue); finish: instruction2_t with
    FINISH_CHUNK on INSTRUCTION2 (the sim executes the queued actions first)."""
    m = instruction_t() if mode == "drop" else instruction2_t()
    m.utime = now_us()
    m.sim_id, m.env_id, m.episode_id = sim_id, env, episode
    m.text, m.apply_at_step, m.source = text, at_step, source
    if mode == "drop":
        return bus.publish(INSTRUCTION, m)
    m.queue_at_switch = instruction2_t.FINISH_CHUNK
    bus.publish(INSTRUCTION2, m)


def is_rejected_instruction(e) -> bool:
    return e.type == event_t.REJECTED_INPUT and e.message.startswith((INSTRUCTION + ":", INSTRUCTION2 + ":"))


def running_envs(sims: dict, targets, env: int) -> list:
    """(sim_id, env) of the target envs whose heartbeat says an episode is running."""
    return [(sid, e) for sid in targets for e, st in enumerate(sims[sid].env_status) if st in RUNNING and env in (-1, e)]


def no_episode(bus: Bus, sims: dict, targets, args: Args) -> None:
    """Refuse (UserError, with how to start one) unless a target env runs an episode; a heartbeat that says
    none may be up to one heartbeat period old, so a fresh one is awaited before refusing."""
    if running_envs(sims, targets, args.env):
        return
    fresh: dict = {}
    sub = bus.subscribe(SIM_INFO, sim_info_t, lambda ch, m: m.sim_id in targets and fresh.setdefault(m.sim_id, m))
    t_end = time.time() + 1.1
    while time.time() < t_end and len(fresh) < len(targets):
        bus.handle(0.05)
    bus.lc.unsubscribe(sub)
    sims.update(fresh)
    if not running_envs(sims, targets, args.env):
        where = f"sim {' / '.join(targets)} {'env ' + str(args.env) if args.env >= 0 else 'any env'}"
        raise UserError(f"no running episode on {where}: start one, e.g. tools/record_episode.py --seed 3 "
                        f"(with tools/expert.py or tools/serve_policy.py running) or tools/evaluate.py")


def inject_now(bus: Bus, sims: dict, args: Args) -> int:
    """Now (--at-step -1): wait --confirm-s for the envs' APPLIED events; --at-step K: until each running
    target env applied it at K (or its episode ended, or --timeout-s). One JSON line per applied env."""
    targets = targets_for(args.instruction, sims)
    no_episode(bus, sims, targets, args)
    running = running_envs(sims, targets, args.env)
    events: list = []
    bus.subscribe(EVENT, event_t, lambda ch, e: e.sim_id in targets and events.append(e))
    for sid, text in targets.items():
        publish(bus, sid, args.env, text, args.at_step, mode=args.switch_mode)
    printed: set = set()

    def report() -> None:
        for e in events:
            if e.type == event_t.INSTRUCTION_APPLIED and (e.sim_id, e.env_id) not in printed:
                printed.add((e.sim_id, e.env_id))
                print(json.dumps(dict(sim_id=e.sim_id, env=e.env_id, step=e.step, instruction=targets[e.sim_id])),
                      flush=True)

    def settled() -> set:   # envs that applied it, refused it, or (--at-step) ended their episode first
        return {(e.sim_id, e.env_id) for e in events if e.type == event_t.INSTRUCTION_APPLIED
                or is_rejected_instruction(e) or (args.at_step >= 0 and e.type == event_t.EPISODE_END)}
    if args.at_step >= 0:
        print(f"inject: waiting for step {args.at_step} on {', '.join(f'{s}/{e}' for s, e in running)}",
              file=sys.stderr, flush=True)
        t_end = time.time() + args.timeout_s if args.timeout_s > 0 else float("inf")
    else:
        t_end = time.time() + args.confirm_s
    while time.time() < t_end and not settled() >= set(running):
        bus.handle(0.05)
        report()
    bad = [f"sim {e.sim_id} env {e.env_id}: {e.message}" for e in events if is_rejected_instruction(e)]
    if bad:
        raise UserError("rejected: " + "; ".join(bad))
    if not printed:
        raise UserError(f"no env applied it within --confirm-s {args.confirm_s} s" if args.at_step < 0 else
                        f"no env applied it at step {args.at_step}: its episode ended first, or --timeout-s")
    return 0


def load_schedule(path: str, sims: dict) -> dict:
    """sim_id -> [(instruction, at_step or None, when task index or None)]; refuses bad entries."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: {e}") from None
    if not isinstance(data, list) or not data:
        raise UserError(f"{path}: want a non-empty JSON list of entries, got {type(data).__name__}")
    plans: dict = {sid: [] for sid in sims}
    for k, e in enumerate(data):
        ok = isinstance(e, dict) and set(e) in ({"instruction"}, {"instruction", "at_step"}, {"instruction", "when"})
        if not ok or not isinstance(e["instruction"], str) or not isinstance(e.get("when", ""), str) \
                or type(e.get("at_step", 0)) is not int or e.get("at_step", 0) < 0:
            raise UserError(f'{path}: entry {k}: want {{"instruction": TEXT}} with at most one of "at_step": STEP>=0 '
                            f'or "when": TASK, got {json.dumps(e)}')
        for sid, info in sims.items():
            i, w = resolve(e["instruction"], info), resolve(e.get("when", ""), info) if "when" in e else None
            if i < 0 or w == -1:
                bad = e["instruction"] if i < 0 else e["when"]
                raise UserError(f"{path}: entry {k}: unknown {'instruction' if i < 0 else 'task'} {bad!r} "
                                f"for sim {sid}; known: {known({sid: info})}")
            plans[sid].append((info.task_instructions[i], e.get("at_step"), w))
    return plans


@dataclass
class Chain:
    """One env's progress through the schedule."""
    sim_id: str
    env: int
    plan: list
    episode: int | None = None  # the episode it is bound to (first one seen running)
    k: int = 0                  # next entry
    sent: bool = False          # entry k published, not yet applied
    trigger_step: int = -1
    error: str = ""

    @property
    def over(self) -> bool:
        return bool(self.error) or self.k == len(self.plan)


def run_schedule(bus: Bus, sims: dict, args: Args) -> int:
    plans = load_schedule(args.schedule, sims)
    chains = {(sid, e): Chain(sid, e, plans[sid]) for sid, info in sims.items() for e in range(info.n_envs)
              if args.env == e or (args.env < 0 and info.env_status[e] in RUNNING)}
    if not chains:
        raise UserError("no env is running an episode (pass --env N to wait for one)")

    def fail(c: Chain, why: str) -> None:
        c.error = f"sim {c.sim_id} env {c.env}: {why}"
        print(f"error: {c.error}", file=sys.stderr)

    def on_obs(ch, o):
        c = chains.get((o.sim_id, o.env_id))
        if c is None or c.over or (c.episode is None and o.episode_over):
            return
        if c.episode is None:
            c.episode = o.episode_id
        if o.episode_id != c.episode:
            return fail(c, f"episode {c.episode} ended before entry {c.k} was applied")
        text, at, when = c.plan[c.k]
        if at is not None and o.step > at and not c.sent:
            return fail(c, f"entry {c.k}: at_step {at} already passed (env at step {o.step})")
        if not c.sent and not o.episode_over and (when is None or o.first_success_step[when] >= 0):
            c.trigger_step = at if at is not None else o.first_success_step[when] if when is not None else o.step
            publish(bus, c.sim_id, c.env, text, -1 if at is None else at, c.episode, instruction_t.SCHEDULE,
                    args.switch_mode)
            c.sent = True
        if o.episode_over:  # the last entry's APPLIED event comes before this observation
            fail(c, f"episode {c.episode} ended at step {o.step} before entry {c.k} was applied")

    def on_event(ch, e):
        c = chains.get((e.sim_id, e.env_id))
        if c is None or c.over or not c.sent or e.episode_id != c.episode:
            return
        if e.type == event_t.INSTRUCTION_APPLIED:
            print(json.dumps(dict(entry=c.k, sim_id=c.sim_id, env=c.env, step=e.step, trigger_step=c.trigger_step,
                                  instruction=c.plan[c.k][0])), flush=True)
            c.k, c.sent = c.k + 1, False
        elif is_rejected_instruction(e):
            fail(c, f"entry {c.k} rejected: {e.message}")

    bus.subscribe(OBS, observation_t, on_obs)
    bus.subscribe(EVENT, event_t, on_event)
    print(f"inject: following {', '.join(f'{s}/{e}' for s, e in chains)} through {len(plans[next(iter(sims))])} "
          "entries", file=sys.stderr, flush=True)
    t_end = time.time() + args.timeout_s if args.timeout_s > 0 else float("inf")
    while not all(c.over for c in chains.values()):
        if time.time() > t_end:
            raise UserError(f"timed out after {args.timeout_s} s: " + "; ".join(
                f"{c.sim_id}/{c.env} at entry {c.k}" for c in chains.values() if not c.over))
        bus.handle(0.1)
    return 1 if any(c.error for c in chains.values()) else 0


class Console:
    """Line input from a terminal (cbreak mode, own echo, a status line redrawn in place) or a pipe."""

    def __init__(self):
        self.fd, self.buf, self.status = sys.stdin.fileno(), "", ""
        self.tty = os.isatty(self.fd)
        self.decoder = codecs.getincrementaldecoder("utf-8")(errors="replace")
        if self.tty:
            self.saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)

    def close(self) -> None:
        if self.tty:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self.saved)
            sys.stdout.write("\n")

    def draw(self) -> None:
        if self.tty:
            room = shutil.get_terminal_size().columns - len(self.buf) - 4
            sys.stdout.write("\r\x1b[K" + self.status[:max(room, 0)] + " > " + self.buf)
            sys.stdout.flush()

    def say(self, text: str) -> None:
        sys.stdout.write(("\r\x1b[K" if self.tty else "") + text + "\n")
        self.draw()

    def lines(self) -> list:
        """Complete lines typed since the last call; None in the list means end of input."""
        data = os.read(self.fd, 4096)
        out: list = [] if data else [None]
        for ch in self.decoder.decode(data):
            if ch in "\r\n":
                out.append(self.buf)
                self.buf = ""
            elif ch in "\x7f\b":
                self.buf = self.buf[:-1]
            elif ch == "\x15":  # ^U
                self.buf = ""
            elif ch == "\x04" and not self.buf:  # ^D
                out.append(None)
            elif ch.isprintable():
                self.buf += ch
        self.draw()
        return out


def interactive(bus: Bus, sims: dict, args: Args) -> int:
    sid, env = args.sim_id or next(iter(sims)), max(args.env, 0)
    con, st = Console(), {"obs": None, "dirty": True, "history": []}
    where = (f"{'env ' + str(args.env) if args.env >= 0 else 'every env'} of "
             f"{'sim ' + sid if args.sim_id else 'every sim'}")
    listing = "\n".join(f"  {i:2d}  {ins}" for i, ins in enumerate(sims[sid].task_instructions))

    def status() -> str:
        o = st["obs"]
        if o is None:
            return f"[{sid}/{env}: no observation yet]"
        return (f"[{sid}/{env} episode {o.episode_id} step {o.step}/{o.step_limit}{' over' if o.episode_over else ''}"
                f" | {o.instruction!r} since step {o.instruction_step}]")

    def on_obs(ch, o):
        if (o.sim_id, o.env_id) != (sid, env):
            return
        p = st["obs"]
        if p is None or p.episode_id != o.episode_id:
            st["history"] = [(o.instruction_step, o.instruction)]
            con.say(f"episode {o.episode_id} at step {o.step}: {o.instruction!r}")
        elif (o.instruction, o.instruction_step) != (p.instruction, p.instruction_step):
            st["history"].append((o.instruction_step, o.instruction))
            con.say(f"step {o.instruction_step}: switched to {o.instruction!r}")
        if o.episode_over and not (p and p.episode_over and p.episode_id == o.episode_id):
            con.say(f"step {o.step}: episode {o.episode_id} over")
        st["obs"], st["dirty"] = o, True

    def on_event(ch, e):
        if e.sim_id in sims and is_rejected_instruction(e):
            con.say(f"error: sim {e.sim_id} env {e.env_id}: {e.message}")

    def command(text: str) -> None:
        if text in ("list", "help", "?"):
            return con.say(listing)
        if text == "history":
            return con.say("\n".join(f"  step {s}: {ins!r}" for s, ins in st["history"]) or "  (none)")
        try:
            targets = targets_for(text, sims)
        except UserError as e:
            return con.say(f"error: {e}")
        for s, ins in targets.items():
            publish(bus, s, args.env, ins, mode=args.switch_mode)
        con.say(f"sent {next(iter(targets.values()))!r} to {where}")

    bus.subscribe(OBS, observation_t, on_obs)
    bus.subscribe(EVENT, event_t, on_event)
    con.say(f"inject: instructions for {where}; type one or its number, 'list', 'history', 'quit'\n{listing}")
    last_draw = 0.0
    try:
        while True:
            r, _, _ = select.select([con.fd, bus.lc.fileno()], [], [], 0.1)
            for _ in range(200 if bus.lc.fileno() in r else 0):  # drain the bus, then look at stdin
                if not bus.handle(0):
                    break
            for text in con.lines() if con.fd in r else []:
                if text is None or text.strip().lower() in ("quit", "exit", "q"):
                    return 0
                if text.strip():
                    command(text.strip())
            if st["dirty"] and time.time() - last_draw > 0.1:
                con.status, st["dirty"], last_draw = status(), False, time.time()
                con.draw()
    finally:
        con.close()


def main(args: Args) -> int:
    modes = bool(args.instruction) + bool(args.schedule) + args.interactive
    if modes != 1:
        raise UserError("give exactly one of: an instruction, --schedule FILE, --interactive")
    if args.at_step < -1:
        raise UserError(f"--at-step must be >= 0 (or -1 for now), got {args.at_step}")
    bus = open_bus(args.lcm_url, args.auth_key, "inject")
    sims = discover(bus, args)
    if args.schedule:
        return run_schedule(bus, sims, args)
    if args.interactive:
        return interactive(bus, sims, args)
    return inject_now(bus, sims, args)


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
