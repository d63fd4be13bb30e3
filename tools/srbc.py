"""SRBC: roll out switches where the policy is steerable but unreliable, keep its successes, fine-tune.

    build/resteer-sim --envs 8 --threads 2 &                      # any number of sims on the bus
    .venv/bin/python tools/srbc.py --eval results/base_quick --group pair --max-rollouts 3000 \\
        --collect-checkpoint ckpt/base/policy --init ckpt/steergen/policy --out runs/srbc
    # add --cmi results/cmi (a tools/cmi.py --out) for the low-CMI pool; --rounds 2 to iterate

1. Select switch configurations (source i, target j, switch step k >= --min-k): pool "eval" =
   cells of an evaluation (tools/evaluate.py) with success rate in --band (inclusive) and j != i
   (--group cell: per (i, j, k); pair: per (i, j) over its k, then every evaluated k; an indexed
   result's directory, with rollouts.jsonl.zst, works as it is); pool "cmi" =
   the (i, j, k) of low-CMI tuples (tools/cmi.py low_cmi.json, or cmi_states.jsonl re-selected
   with --cmi-fraction). --plain --min-k 0 on a --single-task evaluation selects the plain
   rollouts (i, i, 0) instead: the policy's own plain-task successes. -> <out>/selection.json.
2. Collect rollouts of the current policy through the sims on the bus (tools/evaluate.py with
   --record): repeats in batches of --batch (0-9 for every configuration, then 10-19 for those
   with < --successes successes, ...) up to --attempts (--give-up N: none after N rollouts without
   a success); --max-rollouts caps a round, spread repeat by repeat over the configurations
   (--order config: configuration by configuration, as before); keep each configuration's
   successes with the smallest repeat indices. The kept set is a pure function of the per-key outcomes, which
   are deterministic (layout seed from the key and seed + round in the srbc namespace of
   tools/seeds.py, disjoint from every evaluation's; policy noise per state). --collect-noise above
   the evaluated 0.5 explores: the collecting policy samples farther from its mode; --lift-steps N
   serves it with tools/serve_policy.py's fixed release-and-lift for N steps after each switch.
3. Label: a kept episode's frames carry their observation's instruction, i.e. [0, k) the source
   and [k, T) the target (checked); dataset source tag `srbc`. --prefix drop keeps only [k, T):
   re-learning the policy's own [0, k) at weight 15 round after round amplifies its drift (it
   slowed ReSteer-X's stove approach each round, docs/results.md).
4. Mix --total episodes from the pools (--ratio eval:cmi, --mix random|stratified|balanced over
   --strata; a pool's shortfall is filled from the other episodes) -> round-NN/srbc.rsd.zst.
5. Fine-tune (tools/train_bc.py, --init) on --train-data plus the SRBC set at --srbc-weight.
Round r > 0 collects with and fine-tunes from round r-1's policy. --policy serve starts
tools/serve_policy.py on the round's checkpoint (no other policy process may answer on the bus);
--policy bus uses the one already running (then collect.json's "checkpoint" is only what you
said). Re-running the same command resumes every stage and gives identical outputs (more
--rounds continue a finished run). Outputs: <out>/config.json, selection.json, round-NN/
{collect/rollouts.jsonl, collect/logs/*.lcmlog.zst, collect.json, mix.json, srbc.rsd.zst,
ckpt/, round.json}, each with the resolved configuration and a format version.
stdout: one JSON line (the final checkpoint, per round: rollouts, kept, episodes, checkpoint).
--cameras agentview,wrist also records the rollouts' frames of those cameras (RESTEER_IMAGE_<CAMERA>) and
writes srbc.rsd.zst with them (log_to_dataset.py --images): start the sims with
`--cameras agentview,wrist --camera-hz 20 --camera-size 224` (a frame every control step). Without it nothing changes.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import shlex
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import zstandard

import cli
import cmi
import compare_policies
import dataset
import evaluate
import lcmlog
import log_to_dataset
import procs
import seeds
import srbc_plan as plan
import train_bc
from cli import UserError

ROOT = Path(__file__).resolve().parents[1]

FORMAT_VERSION = 1
RUNTIME = ("lcm_url", "sims", "discover_s", "stop_after", "rounds")   # do not change any result
# options added later: left out of config.json at these values (earlier runs resume)
LATER_DEFAULTS = {"cameras": "", "order": "config", "give_up": 0, "collect_noise": 0.5, "plain": False, "lift_steps": 0}
POOLS = ("eval", "cmi")


@dataclass
class Args:
    out: str = "runs/srbc"         # output directory: config.json, selection.json, round-NN/
    eval: str = ""                 # evaluation directory (rollouts.jsonl, summary.json) -> pool "eval"
    cmi: str = ""                  # low_cmi.json, cmi_states.jsonl or a tools/cmi.py --out dir -> pool "cmi"
    band: str = "0.2:0.9"          # eval pool: success-rate band lo:hi, both inclusive
    group: str = "cell"            # eval pool: rate per cell (source, target, k) or per pair (source, target)
    min_rollouts: int = 1          # eval pool: ignore cells (or pairs) with fewer rollouts
    cmi_fraction: float = 0.5      # cmi_states.jsonl input: keep this lowest fraction per source task
    min_k: int = 1                 # drop configurations with switch step < this (k = 0 is no switch)
    plain: bool = False            # eval pool: the plain cells (j == i; with --min-k 0 a --single-task evaluation's) instead of switches
    successes: int = 5             # successes kept per configuration
    attempts: int = 50             # rollouts per configuration at most
    batch: int = 10                # repeat indices per batch
    max_rollouts: int = 0          # rollouts per round at most, spent batch by batch (0 = no cap)
    order: str = "repeat"          # a capped batch: repeat (spread over every configuration) | config (the last ones get none)
    give_up: int = 0               # no more rollouts for a configuration with 0 successes in this many (0 = never)
    max_episodes: int = 0          # kept episodes per round at most, round-robin over configurations (0 = no cap)
    mix: str = "random"            # random | stratified | balanced
    strata: str = "pair"           # strata of stratified/balanced: pair (source, target), config (+ k), target
    ratio: str = "1:1"             # eval:cmi shares of the SRBC set
    total: int = 2000              # episodes in the SRBC set
    prefix: str = "keep"           # keep: [0, k) frames labelled with the source (the paper); drop: only [k, T)
    accumulate: bool = True        # round r mixes the episodes of rounds 0..r (D <- D u D_succ)
    init: str = ""                 # policy checkpoint fine-tuned in round 0 (the SteerGen policy)
    collect_checkpoint: str = ""   # round 0's collecting policy ("" = --init); later rounds: the previous result
    collect_noise: float = 0.5     # --policy serve: flow noise scale of the collecting policy (0.5 = as evaluated; higher explores)
    lift_steps: int = 0            # --policy serve: tools/serve_policy.py --lift-steps N, a fixed release-and-lift for N steps after each switch (0 = off)
    policy: str = "serve"          # serve: start tools/serve_policy.py per round; bus: the one already running (1 round); or a command with {checkpoint} {lcm_url}
    train_data: str = "data/demos.rsd.zst:1,results/steergen/steergen.rsd.zst:3"  # co-training datasets PATH:WEIGHT,...
    srbc_weight: float = 15.0      # co-training weight of the SRBC set (demos : SteerGen : SRBC = 1 : 3 : 15)
    train_mix: str = "frame"       # weights per frame (frame) or per-dataset shares (share): tools/train_bc.py --mix
    train_steps: int = 4000        # fine-tuning optimizer steps per round
    train_lr: float = 1e-4         # fine-tuning peak learning rate
    train_warmup: int = 200        # fine-tuning warm-up steps
    train_batch: int = 256         # fine-tuning batch size
    train_threads: int = 1         # torch threads of the fine-tuning (part of the result)
    rounds: int = 1                # collect -> fine-tune iterations
    seed: int = 1                  # layout seeds of round r from (seed + r, key); mixing from (seed, r)
    step_limit: int = 300          # policy steps per rollout
    warmup_steps: int = 10         # zero-action steps after reset
    lcm_url: str = ""              # LCM provider ("" = LCM default)
    sims: str = ""                 # comma list of sim ids to use ("" = every sim on the bus)
    discover_s: float = 3.0        # wait this long for sims before collecting
    cameras: str = ""              # comma list of cameras to record (the sims must publish them every step; "" = none)
    stop_after: str = ""           # select | collect | mix: stop the last round after this stage

    def check(self) -> None:
        if not self.init:
            raise UserError("--init CHECKPOINT is required (the policy to fine-tune, e.g. the SteerGen one)")
        cli.checkpoint("--init", self.init)
        if self.collect_checkpoint:
            cli.checkpoint("--collect-checkpoint", self.collect_checkpoint)
        log_to_dataset.parse_cameras("--cameras", self.cameras)
        if not self.policy:
            raise UserError("--policy: serve, bus or a command")
        cli.in_range("--collect-noise", self.collect_noise, 0.0, 4.0)
        cli.in_range("--lift-steps", self.lift_steps, 0, 40)
        if self.collect_noise != 0.5 and self.policy != "serve":
            raise UserError("--collect-noise sets the noise of the policy srbc serves: it needs --policy serve")
        if self.lift_steps and self.policy != "serve":
            raise UserError("--lift-steps sets the lift of the policy srbc serves: it needs --policy serve")
        if self.policy == "bus" and self.rounds > 1:
            raise UserError("--policy bus serves one fixed policy: use serve (or a command) for --rounds > 1")
        if not (self.eval or self.cmi):
            raise UserError("give --eval DIR and/or --cmi FILE")
        for f in (eval_rollouts(Path(self.eval)), Path(self.eval) / "summary.json") if self.eval else ():
            cli.in_file("--eval", str(f))
        if self.cmi:
            cli.in_path("--cmi", self.cmi)
        parse_band(self.band)
        cli.choice("--group", self.group, ("cell", "pair"))
        cli.nonneg("--min-rollouts", self.min_rollouts)
        if not 0 < self.cmi_fraction <= 1:
            raise UserError(f"--cmi-fraction must be in (0, 1], got {self.cmi_fraction}")
        cli.nonneg("--min-k", self.min_k)
        cli.positive("--successes", self.successes)
        cli.in_range("--attempts", self.attempts, 1, 100)   # repeat indices < 100 (the layout seed)
        cli.in_range("--batch", self.batch, 1, 100)
        cli.nonneg("--max-rollouts", self.max_rollouts)
        cli.choice("--order", self.order, ("repeat", "config"))
        cli.nonneg("--give-up", self.give_up)
        cli.nonneg("--max-episodes", self.max_episodes)
        cli.choice("--mix", self.mix, ("random", "stratified", "balanced"))
        cli.choice("--strata", self.strata, ("pair", "target", "config"))
        parse_ratio(self.ratio)
        cli.positive("--total", self.total)
        cli.choice("--prefix", self.prefix, ("keep", "drop"))
        if not self.stop_after or self.rounds > 1:   # some round fine-tunes
            for path, _ in train_bc.parse_data(self.train_data):
                cli.in_file("--train-data", path)
        cli.nonneg("--srbc-weight", self.srbc_weight)
        cli.choice("--train-mix", self.train_mix, ("frame", "share"))
        cli.positive("--train-steps", self.train_steps)
        cli.positive("--train-lr", self.train_lr)
        cli.nonneg("--train-warmup", self.train_warmup)
        cli.positive("--train-batch", self.train_batch)
        cli.in_range("--train-threads", self.train_threads, 1, 256)
        cli.positive("--rounds", self.rounds)
        cli.in_range("--seed", self.seed, 0, seeds.MAX_ROLLOUT_SEED - self.rounds + 1)   # seed + round: tools/seeds.py
        cli.positive("--step-limit", self.step_limit)
        cli.nonneg("--warmup-steps", self.warmup_steps)
        if self.sims and not all(self.sims.split(",")):
            raise UserError(f"--sims {self.sims!r}: want a comma list of sim ids")
        cli.nonneg("--discover-s", self.discover_s)
        cli.choice("--stop-after", self.stop_after, ("", "select", "collect", "mix"))
        cli.out_dir("--out", self.out)


def parse_band(band: str, name: str = "--band") -> tuple[float, float]:
    """(lo, hi) of --band lo:hi, 0 <= lo <= hi <= 1."""
    try:
        lo, hi = (float(x) for x in band.split(":"))
    except ValueError:
        raise UserError(f"{name} {band!r}: expected lo:hi") from None
    if not 0 <= lo <= hi <= 1:
        raise UserError(f"{name} {band}: want 0 <= lo <= hi <= 1")
    return lo, hi


def parse_ratio(ratio: str) -> dict:
    """{pool: weight} of --ratio eval:cmi (weights >= 0, not both 0)."""
    try:
        r = dict(zip(POOLS, (float(x) for x in ratio.split(":"))))
    except ValueError:
        raise UserError(f"--ratio {ratio!r}: expected eval:cmi weights, e.g. 1:1") from None
    if len(r) != len(POOLS) or len(ratio.split(":")) != len(POOLS) or \
            not all(0 <= w < float("inf") for w in r.values()) or not sum(r.values()) > 0:
        raise UserError(f"--ratio {ratio}: want two finite weights >= 0, not both 0, e.g. 1:1")
    return r


def write_json(path, obj) -> None:
    lcmlog.write_atomic(str(path), (json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n").encode())


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ---------------------------------------------------------------------------- 1. selection
def read_jsonl(path: Path, data: bytes | None = None) -> list[dict]:
    recs = []
    for n, line in enumerate((path.read_bytes() if data is None else data).splitlines()):
        try:
            recs.append(json.loads(line))
        except ValueError:
            print(f"warning: {path}: ignoring a torn line {n + 1}", file=sys.stderr)
    return recs


def eval_rollouts(d: Path) -> Path:
    """rollouts.jsonl, or the results index's rollouts.jsonl.zst."""
    return d / "rollouts.jsonl" if (d / "rollouts.jsonl").exists() or not (d / "rollouts.jsonl.zst").exists() \
        else d / "rollouts.jsonl.zst"


def load_eval(path: str) -> tuple[list[dict], list[str], str]:
    d = Path(path)
    try:
        tasks = json.loads((d / "summary.json").read_text())["task_instructions"]
        f = eval_rollouts(d)
        data = f.read_bytes()
        if f.suffix == ".zst":    # as results_index writes it; a cut-off file raises; the digest is the plain file's
            data = zstandard.ZstdDecompressor().decompress(data, max_output_size=1 << 31)
        return read_jsonl(f, data), tasks, hashlib.sha256(data).hexdigest()
    except (OSError, ValueError, KeyError, zstandard.ZstdError) as e:
        raise UserError(f"--eval {path}: not an evaluation directory ({e})") from None


def load_cmi(path: str, fraction: float) -> tuple[list[dict], list[str], str]:
    """(low-CMI tuples, instructions, sha256) of low_cmi.json, or of cmi_states.jsonl re-selected."""
    p = Path(path)
    if p.is_dir():
        p = p / "low_cmi.json" if (p / "low_cmi.json").exists() else p / "cmi_states.jsonl"
    try:
        if p.name.endswith(".jsonl"):
            lines = read_jsonl(p)
            if not lines or lines[0].get("format") != "resteer-cmi-states":
                raise ValueError("no resteer-cmi-states header")
            instr = lines[0]["config"]["instructions"]
            states = [x for x in lines[1:] if x.get("type") == "state"]
            low = cmi.summarize(states, instr, SimpleNamespace(low_fraction=fraction))[1]
        else:
            doc = json.loads(p.read_text())
            if doc.get("format") != "resteer-low-cmi":
                raise ValueError(f"format {doc.get('format')!r}, expected resteer-low-cmi")
            low, instr = doc["tuples"], doc["config"]["instructions"]
        return low, instr, sha256(p)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UserError(f"--cmi {path}: {e}") from None


def select(args: Args) -> dict:
    """The configurations with their pools, the task list and the inputs' hashes."""
    lo, hi = parse_band(args.band)
    if args.group not in ("cell", "pair"):
        raise UserError("--group must be cell or pair")
    pools, tasks, inputs = {}, None, {}
    if args.eval:
        recs, tasks, inputs["eval_sha256"] = load_eval(args.eval)
        pools["eval"] = plan.select_eval(recs, lo, hi, args.group, args.min_rollouts, args.min_k, args.plain)
    if args.cmi:
        low, instr, inputs["cmi_sha256"] = load_cmi(args.cmi, args.cmi_fraction)
        if tasks is not None and instr != tasks:
            raise UserError("--eval and --cmi were made with different task lists")
        tasks = instr
        pools["cmi"] = plan.select_cmi(low, args.min_k)
    if not pools:
        raise UserError("give --eval DIR and/or --cmi FILE")
    configs: dict = {}
    for name, sel in pools.items():
        for key, info in sel.items():
            c = configs.setdefault(key, {"source": key[0], "target": key[1], "k": key[2], "pools": []})
            c["pools"].append(name)
            c.update(info)
    bad = [k for k in configs if not (0 <= k[0] < len(tasks) and 0 <= k[1] < len(tasks) and k[2] < args.step_limit)]
    if bad:
        raise UserError(f"configuration {bad[0]} is outside the task list or the step limit")
    return {"configs": [configs[k] for k in sorted(configs)], "tasks": tasks, "inputs": inputs,
            "per_pool": {n: len(s) for n, s in pools.items()}}


# ---------------------------------------------------------------------------- 2. collection
def policy_command(args: Args, checkpoint: str, before: str = "") -> list[str]:
    """The policy process's command line (--policy serve or a command template) for this checkpoint;
    before (serve only): a checkpoint that answers until the switch, this one after it (--switched-checkpoint)."""
    if args.policy != "serve":
        return shlex.split(args.policy.format(checkpoint=checkpoint, lcm_url=args.lcm_url, python=sys.executable))
    cmd = [sys.executable, str(ROOT / "tools" / "serve_policy.py"), "--checkpoint", before or checkpoint,
           "--lcm-url", args.lcm_url, "--gather-ms", "10", "--noise-scale", repr(args.collect_noise)]
    return (cmd + (["--lift-steps", str(args.lift_steps)] if args.lift_steps else [])
            + (["--switched-checkpoint", checkpoint] if before else []))


def start_policy(args: Args, checkpoint: str, log: Path, before: str = ""):
    """The round's policy process (None for --policy bus), once it says it is serving (before: policy_command's)."""
    if args.policy == "bus":
        return None
    # the process runs in the repository root; a run directory means its policy/
    cmd = policy_command(args, str(Path(cli.checkpoint("--collect-checkpoint", checkpoint)).resolve()),
                         str(Path(before).resolve()) if before else "")
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as lf:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=lf, cwd=ROOT)
    try:
        compare_policies.wait_policy(proc, log, 120.0)
    except BaseException:
        stop_policy(proc)
        raise
    return proc


def stop_policy(proc) -> None:
    procs.stop(proc, 10)


def keep_image(ev, ch: str, data: bytes, img) -> None:
    """--cameras: a camera frame of a running rollout goes into its recorded log (after its observation)."""
    ro = ev.running.get((img.sim_id, img.env_id))
    if ro is not None and ro["episode"] == img.episode_id and 0 <= img.step <= ev.args.step_limit:
        ev.keep(ro, img.step, ch, data)


def collect(args: Args, sel: dict, rdir: Path, rnd: int, checkpoint: str) -> dict:
    """Runs the round's plan to the end; returns its collect.json content."""
    cdir = rdir / "collect"
    ea = evaluate.Args(out=str(cdir), lcm_url=args.lcm_url, sims=args.sims, seed=args.seed + rnd,
                       layout_purpose="srbc",   # tools/seeds.py: never an evaluation's (or a demo's) layout
                       step_limit=args.step_limit, warmup_steps=args.warmup_steps, discover_s=args.discover_s,
                       record=str(cdir / "logs"), record_success_only=True, give_up_s=300)   # our policy process
    configs = [(c["source"], c["target"], c["k"]) for c in sel["configs"]]
    planner = lambda d: plan.schedule(configs, d, args.successes, args.attempts, args.batch,  # noqa: E731
                              args.max_rollouts, args.max_episodes, args.order, args.give_up)

    def outcomes() -> dict:   # a success whose log is missing counts as not run
        recs = evaluate.read_records(cdir / "rollouts.jsonl") if (cdir / "rollouts.jsonl").exists() else {}
        return {k: r["success"] for k, r in recs.items()
                if not r["success"] or (cdir / "logs" / evaluate.record_name(k)).exists()}
    done = outcomes()
    missing, planned = planner(done)
    proc = None
    try:
        if missing:
            proc = start_policy(args, checkpoint, rdir / "policy.log")
            ev = evaluate.connect(ea, cdir)
            if args.cameras:
                log_to_dataset.subscribe_images(ev.bus, args.cameras, lambda ch, data, img: keep_image(ev, ch, data, img))
            if ev.tasks != sel["tasks"]:
                raise UserError("the sims on the bus have another task list than the selection's inputs")
            while missing:
                print(f"srbc: round {rnd}: batch of {len(missing)} rollouts", file=sys.stderr)
                evaluate.run_rollouts(ev, missing)
                done = outcomes()
                missing, planned = planner(done)
            ev.records_f.close()
    finally:
        stop_policy(proc)
    keep = plan.kept(configs, planned, done, args.successes, args.max_episodes)
    tried = {c: sum(1 for k in planned if k[:3] == c) for c in configs}
    return {"format": "resteer-srbc-collect", "format_version": FORMAT_VERSION, "round": rnd,
            "checkpoint": checkpoint, "layout_purpose": "srbc", "layout_seed_base": args.seed + rnd,
            "rollouts": len(planned),
            "successes": sum(bool(done[k]) for k in planned), "kept": len(keep),
            "per_config": [{"config": list(c), "rollouts": tried[c], "successes": sum(bool(done[k]) for k in planned
                                                                                    if k[:3] == c),
                            "kept_repeats": [k[3] for k in keep if k[:3] == c]} for c in configs],
            "episodes": [{"round": rnd, "source": k[0], "target": k[1], "k": k[2], "repeat": k[3],
                          "log": str(cdir / "logs" / evaluate.record_name(k))} for k in keep]}


# ---------------------------------------------------------------------------- 3. labels, 5. fine-tune
def build_dataset(episodes: list[dict], path: Path, meta_extra: dict, prefix: str = "keep", images: bool = False) -> dict:
    """The episodes' logs as one `srbc` dataset; checks frames before k carry the source, from k on
    the target; prefix "drop" then keeps only the frames from k on."""
    eps = sorted(episodes, key=lambda e: e["log"])      # the converter's order
    arrays, meta = log_to_dataset.convert(log_to_dataset.Args(inputs=[e["log"] for e in eps], source="srbc",
                                                              only_success=True, images=images))
    if len(arrays["episode_id"]) != len(eps):
        raise UserError(f"{path}: {len(eps)} episodes selected but {len(arrays['episode_id'])} converted")
    for n, e in enumerate(eps):
        s, c = arrays["episode_frame_start"][n], arrays["episode_frame_count"][n]
        tid, step = arrays["task_id"][s:s + c], arrays["step"][s:s + c]
        want = np.where(step < e["k"], e["source"], e["target"])
        if not np.array_equal(tid, want):
            raise UserError(f"{e['log']}: frame labels do not switch from {e['source']} to {e['target']} at {e['k']}")
    meta["srbc"] = meta_extra
    if prefix == "drop":
        arrays, meta = dataset.from_switch(arrays, meta)
    dataset.save(str(path), arrays, meta)
    return {"episodes": len(eps), "frames": int(len(arrays["step"])), "sha256": sha256(path)}


def finetune(args: Args, init: str, srbc_path: Path | None, out: Path) -> str:
    """Fine-tune init on --train-data plus the SRBC set at --srbc-weight (None: without it, the
    equal-steps control) -> out/policy."""
    init = cli.checkpoint("--init", init)              # a run directory means its policy/
    try:
        model = json.loads((Path(init) / "config.json").read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"--init {init}: {e}") from None
    data = ",".join(x for x in (args.train_data, srbc_path and f"{srbc_path}:{args.srbc_weight:g}") if x)
    ta = train_bc.Args(data=data, mix=args.train_mix, out=str(out), init=init, steps=args.train_steps, lr=args.train_lr,
                       warmup=min(args.train_warmup, args.train_steps), batch=args.train_batch,
                       threads=args.train_threads, hidden=model["model"]["hidden"], layers=model["model"]["layers"],
                       joint_vel=bool(model.get("info", {}).get("train", {}).get("joint_vel", False)),
                       seed=args.seed, ckpt_every=max(args.train_steps // 4, 1), progress=sys.stderr.isatty())
    with contextlib.redirect_stdout(sys.stderr):      # our stdout carries only the final JSON line
        train_bc.main(ta)
    return str(out / "policy")


def main(args: Args) -> dict:
    if not args.init:
        raise UserError("--init CHECKPOINT is required (the policy to fine-tune, e.g. the SteerGen one)")
    if args.policy == "bus" and args.rounds > 1:
        raise UserError("--policy bus serves one fixed policy: use serve (or a command) for --rounds > 1")
    if min(args.successes, args.attempts, args.batch, args.rounds, args.total) < 1 or args.batch > 100 \
            or args.attempts > 100:
        raise UserError("--successes, --attempts, --batch, --rounds, --total must be >= 1 (attempts <= 100)")
    if args.stop_after not in ("", "select", "collect", "mix"):
        raise UserError("--stop-after select|collect|mix")
    if args.mix not in ("random", "stratified", "balanced") or args.strata not in ("pair", "target", "config"):
        raise UserError("--mix random|stratified|balanced, --strata pair|target|config")
    if args.prefix not in ("keep", "drop"):
        raise UserError("--prefix keep|drop")
    ratio = parse_ratio(args.ratio)
    out = Path(args.out)
    sel = select(args)
    config = {**{k: v for k, v in asdict(args).items() if k not in RUNTIME and v != LATER_DEFAULTS.get(k, ())},
              **sel["inputs"],                # runs from before these options resume with their old behaviour
              "format_version": FORMAT_VERSION}
    cfg_path = out / "config.json"
    if cfg_path.exists() and json.loads(cfg_path.read_text()) != json.loads(json.dumps(config)):
        raise UserError(f"{out} holds an SRBC run with another configuration or inputs; use another --out")
    write_json(cfg_path, config)
    write_json(out / "selection.json", {"format": "resteer-srbc-selection", "format_version": FORMAT_VERSION,
                                        "config": config, **sel})
    print(f"srbc: {len(sel['configs'])} configurations ({sel['per_pool']})", file=sys.stderr)
    if not sel["configs"]:
        raise UserError("no switch configuration selected (check --band, --group, --min-k, --plain)")
    policy, rounds, pool_of = "", [], {(c["source"], c["target"], c["k"]): c["pools"] for c in sel["configs"]}
    episodes: list[dict] = []
    for rnd in range(args.rounds):
        last, rdir = rnd == args.rounds - 1, out / f"round-{rnd:02d}"
        if last and args.stop_after == "select":
            break
        init = policy or args.init
        col = collect(args, sel, rdir, rnd, policy or args.collect_checkpoint or args.init)
        write_json(rdir / "collect.json", dict(col, config=config))
        print(f"srbc: round {rnd}: {col['kept']} kept of {col['successes']} successes in {col['rollouts']} rollouts",
              file=sys.stderr)
        if last and args.stop_after == "collect":
            break
        new = [dict(e, pools=pool_of[(e["source"], e["target"], e["k"])]) for e in col["episodes"]]
        episodes = episodes + new if args.accumulate else new
        chosen, report = plan.mix(episodes, ratio, args.total, args.mix, args.strata, [args.seed, rnd])
        if not chosen:
            raise UserError(f"round {rnd}: no successful switch to train on")
        mixm = {"format": "resteer-srbc-mix", "format_version": FORMAT_VERSION, "config": config, "round": rnd,
                "pools": report, "episodes": chosen}
        mixm["dataset"] = build_dataset(chosen, rdir / "srbc.rsd.zst", {"config": config, "round": rnd,
                                                                        "format_version": FORMAT_VERSION},
                                        args.prefix, images=bool(args.cameras))
        write_json(rdir / "mix.json", mixm)
        if last and args.stop_after == "mix":
            break
        policy = finetune(args, init, rdir / "srbc.rsd.zst", rdir / "ckpt")
        rounds.append({"round": rnd, "collected_with": col["checkpoint"], "init": init, "rollouts": col["rollouts"],
                       "kept": col["kept"], "srbc_episodes": len(chosen), "dataset": str(rdir / "srbc.rsd.zst"),
                       "checkpoint": policy, "checkpoint_sha256": sha256(Path(policy) / "weights.npz")})
        write_json(rdir / "round.json", {"format": "resteer-srbc-round", "format_version": FORMAT_VERSION,
                                         "config": config, **rounds[-1]})
    result = {"format": "resteer-srbc", "format_version": FORMAT_VERSION, "checkpoint": policy or None,
              "rounds": rounds, "out": str(out)}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
