"""The whole ReSteer loop from scratch: demos -> base -> eval -> CMI -> SteerGen -> fine-tune -> eval -> SRBC -> eval.

    make resteer           # = the quick preset inside the netns wrapper (<= 20 min here)
    .venv/bin/python tools/resteer_loop.py --preset smoke --out runs/resteer_smoke     # ~2 min, for the test
    .venv/bin/python tools/resteer_loop.py --preset full --write-docs      # paper scale, docs/results/resteer_full.md

Orchestration only: every stage calls an existing tool in-process (collect_demos, log_to_dataset,
train_bc, evaluate, cmi, steergen, srbc), with a private sim daemon on a private udpm URL (ttl=0)
and tools/serve_policy.py started per evaluation. Stages, all outputs under --out:
demos (demos/ and the --extra-demos sets demos_extra<i>/ -> demos.rsd.zst) · base (base/policy) ·
eval_base · cmi_base (states.lcmlog = the first --states-per-task demo episodes of each task
concatenated; the same log scores every checkpoint) · steergen (step-matched bridges at steps
0:50:--sg-stride with --follow-target, selected by the base's low-CMI tuples) · ft_steergen
(--init base, demos:1,steergen:3) · eval/cmi · srbc (tools/srbc.py on eval_steergen, pair band,
collect = the SteerGen policy (the smoke preset: the scripted expert, --srbc-policy), fine-tuned from
--srbc-init steergen|base on demos : bridges : SRBC = --srbc-weights, per frame or as
per-dataset shares (--srbc-mix frame|share), --srbc-prefix keep|drop, --srbc-rounds: the last
round's checkpoint is the row; quick and full: the best oracle-free recipe measured, pair band 0.1:0.9,
batches of 4 up to 20 attempts, --give-up 4, 1:3:4 per frame, prefix drop; smoke: the paper's 1:3:15,
keep) · eval/cmi · with --steps-control 1 (every preset) ft_control: the equal-steps control, SRBC's
init fine-tuned for SRBC's steps x rounds on demos : bridges alone (same weights, learning rate,
warm-up and seed as SRBC's fine-tune, no SRBC episode) · eval/cmi, and results.md gives SRBC's
paired difference to it (extra steps alone raise a SteerGen policy not yet converged) · cast
(CAST-style: the selected bridges cut to their first --snippet-frames frames, fine-tuned from base
on demos:1,cast:3) · eval/cmi ·
with --sg-random 1 also a random SteerGen subset of the same size (H3) · --lift-steps N serves every
evaluation (the base's too) with tools/serve_policy.py's fixed release-and-lift for N steps after each switch
(docs/results/switch_lift.md), --collect-lift-steps N the served SRBC collection · --base-before-switch 1
serves every evaluation but the base's with the base until the switch and the stage's checkpoint after it
(serve_policy.py --switched-checkpoint: plain rollouts are the base's; docs/results/full_protocol.md).
Quick and full serve their evaluations the way that met the full-protocol target: lift 8, the base until the
switch (smoke: neither), the SRBC collection without the lift · results (results.md:
scores ± SE, single-task success (j = i, k = 0), CMI, curves, figures, stage wall times, Pearson r of CMI vs
steerability with a scatter plot). Base and SRBC are evaluated with --eval-repeats rollouts per
cell, the side checkpoints (SteerGen, the control, CAST-style, random subset) with --side-repeats. A stage
whose output is complete is skipped (the tools resume themselves otherwise); config.json holds the
resolved presets (a rerun with other values is refused), stages.json every stage's wall time
(both atomic; an interrupted stage's time counts). --seed s: train_bc seed s in every training
stage, srbc seed s + 1 (demos, bridges, evaluations and CMI do not depend on it), so recipes can
be compared over seeds. stdout: the results table.
"""
from __future__ import annotations

import blas_pin  # noqa: F401  (first: the same OpenBLAS kernels on every CPU)
import contextlib
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

import cli
import cmi
from cmi_vs_steerability import pearson
import collect_demos
import dataset
import evaluate
import lcmlog
import log_to_dataset
import procs
import seeds
import srbc
import steer_scores
import steergen
import train_bc
import waypoints
from cli import UserError

ROOT = Path(__file__).resolve().parents[1]

FORMAT_VERSION = 1
# preset constants; each has a flag of the same name (-1 / "" = the preset's value)
QUICK = dict(tasks="all", per_task=10, hidden=256, layers=3, batch=256, base_steps=3000, ft_steps=1500, ft_lr=1e-4,
             srbc_steps=1500, eval_quick=1, eval_sources="3,4,6", eval_targets="all", eval_steps="0:100:5",
             eval_repeats=1, step_limit=300, states_per_task=2, cmi_steps="0:50:10", cmi_samples=32,
             cmi_low_fraction=0.5, sg_stride=10, sg_demo_pairs=1, sg_random=0, srbc_max_rollouts=300, srbc_total=2000,
             srbc_policy="serve", snippet_frames=5, side_repeats=1, extra_demos="", seed=0, srbc_mix="frame",
             srbc_init="steergen", srbc_rounds=1, srbc_order="repeat",
             # the best oracle-free SRBC recipe measured against SteerGen (docs/results/srbc_budget.md: spread W 4,
             # 3 training seeds); against SteerGen fine-tuned as long it helps only once SteerGen has converged
             # (docs/results/srbc_rounds.md, srbc_converged.md)
             srbc_band="0.1:0.9", srbc_attempts=20, srbc_batch=4, srbc_give_up=4, srbc_weights="1:3:4",
             srbc_prefix="drop", steps_control=1,
             # served as the recipe that met the full-protocol target (docs/results/full_protocol.md): the base
             # until the switch, then lift 8 and the refined policy; collected without the lift (a lift-collected
             # set scores lower served with the lift, docs/results/switch_lift.md)
             lift_steps=8, base_before_switch=1, collect_lift_steps=0)
PRESETS = {
    "smoke": dict(QUICK, tasks="open_middle_drawer,turn_on_stove", per_task=4, hidden=64, layers=2, batch=64,
                  base_steps=1500, ft_steps=300, srbc_steps=300, eval_quick=0, eval_sources="0,9", eval_targets="0,9",
                  eval_steps="0:20:10", eval_repeats=2, step_limit=150, cmi_steps="0:50:25", cmi_samples=8,
                  cmi_low_fraction=1.0, sg_stride=25, sg_demo_pairs=2, srbc_band="0:1", srbc_attempts=8,
                  srbc_batch=4, srbc_max_rollouts=32, srbc_total=20, srbc_policy="expert", side_repeats=1,
                  extra_demos="turn_on_stove:2:500:1", srbc_order="config", srbc_give_up=0, srbc_weights="1:3:15",
                  srbc_prefix="keep", lift_steps=0, base_before_switch=0),   # the paper's weights and labels
                  # (the expert never needs a give-up), every policy served alone
    "quick": QUICK,
    # the bundled base's demos and steps; base and SRBC on the full protocol (20,000 rollouts each), the
    # side checkpoints (SteerGen, CAST-style, random subset) on the full grid with 2 repeats: <= 4 h here;
    # SteerGen fine-tuned 24,000 steps, until more steps no longer help: SRBC adds only on a converged
    # SteerGen (docs/results/srbc_converged.md; 8,000 + 16,000 steps there)
    "full": dict(QUICK, per_task=50, base_steps=48000, ft_steps=24000, srbc_steps=4000, eval_quick=0,
                 eval_sources="all", eval_repeats=10, side_repeats=2, states_per_task=5, cmi_steps="0:50:5",
                 sg_stride=1, sg_random=1, srbc_max_rollouts=8000,
                 extra_demos="push_plate_to_front_of_stove:250:500:0,open_top_drawer_put_bowl_inside:50:500:2"),
}
# smoke only: a few-hundred-step policy never succeeds after a switch, so SRBC collects with the scripted expert
EXPERT = f"{sys.executable} {ROOT / 'tools' / 'expert.py'} --lcm-url {{lcm_url}}"
ROWS = {"base": "base", "steergen": "+SteerGen", "srbc": "+SteerGen+SRBC",
        "control": "equal-steps control (no SRBC set)", "cast": "CAST-style",
        "steergen_random": "+SteerGen (random subset)"}
FULL_REPEAT_LABELS = ("base", "srbc")   # evaluated with --eval-repeats; the side checkpoints with --side-repeats
# keys added after runs were published: an older run's config.json lacks them and resumes with this value
# (None: the preset's; a function: of the saved configuration)
LATER_KEYS = {"steps_control": None, "lift_steps": 0, "base_before_switch": 0,
              "collect_lift_steps": lambda saved: saved.get("lift_steps", 0)}   # lift_steps served both, once
CHOICES = dict(srbc_policy=("serve", "expert"), srbc_mix=("frame", "share"), srbc_init=("steergen", "base"),
               srbc_prefix=("keep", "drop"), srbc_order=("repeat", "config"))


@dataclass
class Args:
    preset: str = "quick"          # smoke | quick | full: the constants below left at -1 / "" take its values
    out: str = ""                  # output directory ("" = runs/resteer_<preset>)
    write_docs: bool = False       # also write docs/results/resteer_<preset>.md, figures in docs/results/resteer_<preset>/
    lcm_url: str = ""              # use the sim daemon on this bus ("" = start a private one, udpm ttl=0)
    sim_id: str = "resteer"        # id of that sim daemon
    envs: int = 16                 # envs of the private sim daemon
    threads: int = 2               # physics threads of the private sim daemon
    tasks: str = ""                # demo tasks: comma list of names (waypoints.TASKS) or all
    per_task: int = -1             # demonstrations per task
    hidden: int = -1               # policy velocity MLP width
    layers: int = -1               # policy velocity MLP hidden layers
    batch: int = -1                # training batch (every training stage)
    base_steps: int = -1           # optimizer steps of the base policy (from scratch, lr 3e-4)
    ft_steps: int = -1             # fine-tuning steps of the SteerGen and CAST-style policies
    ft_lr: float = -1.0            # peak learning rate of every fine-tune (SRBC too)
    srbc_steps: int = -1           # SRBC fine-tuning steps
    eval_quick: int = -1           # 1: evaluate.py --quick grid (k = 0, 20, .., 80, 1 repeat); 0: --eval-steps x --eval-repeats
    eval_sources: str = ""         # evaluated source tasks (indices or all)
    eval_targets: str = ""         # evaluated target tasks (indices or all)
    eval_steps: str = ""           # switch steps start:stop:stride (eval_quick 0)
    eval_repeats: int = -1         # rollouts per cell (eval_quick 0)
    step_limit: int = -1           # policy steps per rollout (evaluations and SRBC collection)
    states_per_task: int = -1      # CMI states log: the first N demo episodes of each task
    cmi_steps: str = ""            # CMI states: steps start:stop:stride of those episodes
    cmi_samples: int = -1          # CMI: action chunks per instruction and state
    cmi_low_fraction: float = -1.0  # base CMI: the low-CMI tuples are this lowest fraction per source task
    sg_stride: int = -1            # SteerGen: bridges at steps 0:50:stride
    sg_demo_pairs: int = -1        # SteerGen: demo j of A -> demo j of B for j < this
    sg_random: int = -1            # 1: also a random SteerGen subset of the CMI subset's size, fine-tuned + evaluated (H3)
    srbc_band: str = ""            # SRBC: success-rate band lo:hi of (source, target) pairs in eval_steergen
    srbc_attempts: int = -1        # SRBC: rollouts per configuration at most
    srbc_batch: int = -1           # SRBC: repeats per batch
    srbc_max_rollouts: int = -1    # SRBC: rollouts at most
    srbc_order: str = ""           # SRBC: a capped batch spread repeat by repeat (repeat) or configuration by configuration (config)
    srbc_give_up: int = -1         # SRBC: no more rollouts for a configuration with 0 successes in this many (0 = never)
    srbc_total: int = -1           # SRBC: episodes in the SRBC set
    srbc_policy: str = ""          # SRBC collection: serve (the SteerGen policy's own rollouts) or expert (smoke only)
    snippet_frames: int = -1       # CAST-style: frames kept of each bridge (its first action snippet)
    side_repeats: int = -1         # rollouts per cell of the SteerGen, CAST-style and random-subset evaluations (eval_quick 0)
    extra_demos: str = ""          # more demos of some tasks: comma list of task:count:seed_base:expert_seed, or none
    seed: int = -1                 # training seed: train_bc --seed of every training stage, srbc --seed seed + 1
    srbc_mix: str = ""             # SRBC fine-tune weights: frame (per-frame multipliers) or share (per-dataset shares)
    srbc_weights: str = ""         # SRBC fine-tune weights D:B:S of demos : SteerGen bridges : SRBC set
    srbc_init: str = ""            # SRBC fine-tune (round 0) from steergen (the SteerGen policy) or base (D u D_succ)
    srbc_prefix: str = ""          # SRBC episodes: keep the [0, k) source prefix or drop it (srbc --prefix)
    srbc_rounds: int = -1          # SRBC collect -> fine-tune rounds (srbc --rounds); the last round's is the row
    steps_control: int = -1        # 1: also the equal-steps control (SRBC's init, SRBC's steps, no SRBC set), evaluated
    lift_steps: int = -1           # serve every evaluation with tools/serve_policy.py --lift-steps N (0 = off)
    collect_lift_steps: int = -1   # serve the SRBC collection (srbc_policy serve) with --lift-steps N (0 = off)
    base_before_switch: int = -1   # 1: every evaluation but the base's serves the base until the switch, its checkpoint after (serve_policy.py --switched-checkpoint; 0 = off)

    def check(self) -> None:
        """The preset with its overrides, every value checked (nothing runs yet)."""
        c = resolve(self)
        extra_demo_sets(c["extra_demos"])
        for n in ([] if c["tasks"] == "all" else c["tasks"].split(",")):
            if n not in waypoints.TASKS:
                raise UserError(f"--tasks: unknown task '{n}' (known: {', '.join(waypoints.TASKS)})")
        cli.in_range("--per-task", c["per_task"], 1, 1000)
        for k in ("hidden", "layers", "batch", "base_steps", "ft_steps", "srbc_steps", "ft_lr", "step_limit",
                  "states_per_task", "sg_stride", "sg_demo_pairs", "srbc_total", "snippet_frames"):
            cli.positive("--" + k.replace("_", "-"), c[k])
        for k in ("eval_repeats", "side_repeats", "srbc_attempts", "srbc_batch"):
            cli.in_range("--" + k.replace("_", "-"), c[k], 1, 100)   # repeat indices < 100
        cli.choice("--eval-quick", c["eval_quick"], (0, 1))
        cli.choice("--sg-random", c["sg_random"], (0, 1))
        cli.choice("--steps-control", c["steps_control"], (0, 1))
        cli.in_range("--lift-steps", c["lift_steps"], 0, 40)
        cli.in_range("--collect-lift-steps", c["collect_lift_steps"], 0, 40)
        cli.choice("--base-before-switch", c["base_before_switch"], (0, 1))
        cli.task_list("--eval-sources", c["eval_sources"])
        cli.task_list("--eval-targets", c["eval_targets"])
        cli.slice_steps("--eval-steps", c["eval_steps"], below=c["step_limit"])
        cli.slice_steps("--cmi-steps", c["cmi_steps"])
        cli.in_range("--cmi-samples", c["cmi_samples"], 2, 4096)
        if not 0 < c["cmi_low_fraction"] <= 1:
            raise UserError(f"--cmi-low-fraction must be in (0, 1], got {c['cmi_low_fraction']}")
        srbc.parse_band(c["srbc_band"], "--srbc-band")
        cli.nonneg("--srbc-max-rollouts", c["srbc_max_rollouts"])
        cli.in_range("--envs", self.envs, 1, 4096)
        cli.in_range("--threads", self.threads, 1, 256)
        if not self.sim_id:
            raise UserError("--sim-id must not be empty")
        cli.out_dir("--out", self.out or f"runs/resteer_{self.preset}")


def extra_demo_sets(spec: str) -> list[tuple[str, int, int, int]]:
    """'task:count:seed_base:expert_seed,...' -> tuples. Layout seeds are seeds.demo: seed_base + 1000 t + i
    (collect_demos; the demo namespace, never an evaluation's), so a seed_base >= per_task keeps them
    apart from the main set's."""
    sets = []
    for item in filter(None, "" if spec == "none" else spec.split(",")):
        parts = item.split(":")
        try:
            task, n, seed_base, expert_seed = parts[0], *map(int, parts[1:])
        except ValueError:
            raise UserError(f"--extra-demos {item!r}: task:count:seed_base:expert_seed") from None
        if task not in waypoints.TASKS or not 1 <= n <= seeds.MAX_DEMOS_PER_TASK:
            raise UserError(f"--extra-demos {item!r}: unknown task or count not in [1, {seeds.MAX_DEMOS_PER_TASK}]")
        if not 0 <= seed_base <= seeds.MAX_SEED_BASE:
            raise UserError(f"--extra-demos {item!r}: seed_base not in [0, {seeds.MAX_SEED_BASE}] (tools/seeds.py)")
        sets.append((task, n, seed_base, expert_seed))
    return sets


def write_json(path: Path, obj, sort_keys: bool = True) -> None:
    lcmlog.write_atomic(str(path), (json.dumps(obj, indent=1, sort_keys=sort_keys) + "\n").encode())


def resolve(args: Args) -> dict:
    if args.preset not in PRESETS:
        raise UserError(f"--preset {args.preset!r}: one of {', '.join(PRESETS)}")
    cfg = dict(PRESETS[args.preset], preset=args.preset, format_version=FORMAT_VERSION)
    for k, v in PRESETS[args.preset].items():
        given = getattr(args, k)
        if given not in (-1, ""):
            cfg[k] = type(v)(given)
    for k, options in CHOICES.items():
        cli.choice("--" + k.replace("_", "-"), cfg[k], options)
    srbc_weights(cfg["srbc_weights"])
    cli.positive("--srbc-rounds", cfg["srbc_rounds"])       # srbc seed + round: tools/seeds.py
    cli.nonneg("--srbc-give-up", cfg["srbc_give_up"])
    cli.in_range("--seed", cfg["seed"], 0, seeds.MAX_ROLLOUT_SEED - cfg["srbc_rounds"])
    return cfg


def srbc_weights(spec: str) -> tuple[float, float, float]:
    """'D:B:S' -> the weights of demos, SteerGen bridges and the SRBC set (finite, >= 0, not all 0)."""
    try:
        w = tuple(float(x) for x in spec.split(":"))
    except ValueError:
        w = ()
    if len(w) != 3 or not all(math.isfinite(x) and x >= 0 for x in w) or not sum(w) > 0:
        raise UserError(f"--srbc-weights {spec!r}: want D:B:S, three finite weights >= 0, not all 0, e.g. 1:3:15")
    return w


def srbc_round(c: dict, out: Path) -> Path:
    """The SRBC run's last round directory: its ckpt/policy is the loop's SRBC checkpoint, round.json the marker."""
    return out / "srbc" / f"round-{c['srbc_rounds'] - 1:02d}"


def srbc_args(c: dict, out: Path, sim_id: str) -> srbc.Args:
    """tools/srbc.py's arguments of the SRBC stage (the bus is added when it runs). Round 0 collects with the
    SteerGen policy and fine-tunes --srbc-init; later rounds collect with and fine-tune the previous result."""
    d, b, s = srbc_weights(c["srbc_weights"])
    base, sg = out / "base" / "policy", out / "ft_steergen" / "policy"
    return srbc.Args(out=str(out / "srbc"), eval=str(out / "eval_steergen"), group="pair", band=c["srbc_band"],
                     init=str(base if c["srbc_init"] == "base" else sg), collect_checkpoint=str(sg),
                     train_data=f"{out / 'demos.rsd.zst'}:{d:g},{out / 'steergen' / 'steergen.rsd.zst'}:{b:g}",
                     srbc_weight=s, train_mix=c["srbc_mix"], prefix=c["srbc_prefix"], rounds=c["srbc_rounds"],
                     seed=c["seed"] + 1, attempts=c["srbc_attempts"], batch=c["srbc_batch"],
                     max_rollouts=c["srbc_max_rollouts"], order=c["srbc_order"], give_up=c["srbc_give_up"],
                     total=c["srbc_total"], train_steps=c["srbc_steps"],
                     train_lr=c["ft_lr"], train_warmup=min(200, c["srbc_steps"] // 5), train_batch=c["batch"],
                     step_limit=c["step_limit"], sims=sim_id, discover_s=1.0,
                     policy=EXPERT if c["srbc_policy"] == "expert" else "serve",
                     lift_steps=c["collect_lift_steps"] if c["srbc_policy"] == "serve" else 0)   # the expert needs no lift


def eval_policy(c: dict, url: str, out: Path, label: str) -> tuple[srbc.Args, str]:
    """How an evaluation's policy is served (srbc.start_policy's arguments and its before): with the lift,
    and with --base-before-switch the base answering until the switch (the stage's checkpoint after it)."""
    gated = c["base_before_switch"] and label != "base"
    return (srbc.Args(lcm_url=url, lift_steps=c["lift_steps"]),
            str((out / "base" / "policy").resolve()) if gated else "")


def control_args(c: dict, out: Path) -> srbc.Args:
    """The equal-steps control: SRBC's fine-tune arguments for all rounds' steps, run without the SRBC set."""
    sa = srbc_args(c, out, "")
    return srbc.Args(**{**asdict(sa), "train_steps": c["srbc_steps"] * c["srbc_rounds"]})


def command(args: Args) -> str:
    """The command line that reproduces this run (flags that differ from the defaults)."""
    parts = [".venv/bin/python tools/resteer_loop.py"]
    for f in fields(Args):
        v = getattr(args, f.name)
        if v != f.default:
            flag = "--" + f.name.replace("_", "-")
            parts.append(flag if v is True else f"--no-{flag[2:]}" if v is False else f"{flag} {shlex.quote(str(v))}")
    return " ".join(parts)


def first_snippet(src: str, dst: str, n_frames: int) -> dict:
    """CAST-style labels: every episode of src cut to its first n_frames frames, per-episode arrays kept consistent."""
    a, meta = dataset.load(src)
    start, count = a["episode_frame_start"].astype(np.int64), a["episode_frame_count"].astype(np.int64)
    keep = np.minimum(count, n_frames)
    rel = np.arange(len(a["episode"])) - start[a["episode"]]
    m = rel < keep[a["episode"]]
    cut = count > n_frames                      # these end at the observation of frame n_frames
    fin = (start + n_frames)[cut]
    out = dataset.keep_frames(a, m)
    for k in [k for k in a if k.startswith("final_")]:
        out[k][cut] = a[k[len("final_"):]][fin]
    out["episode_task_id"][cut] = a["task_id"][fin]
    out["episode_success"][cut] = a["task_success"][fin, a["task_id"][fin]]
    out["episode_end_reason"][cut] = 0        # no end event in the cut episode
    d = a["dist_to_go_m"] - np.where(cut, a["dist_to_go_m"][np.minimum(start + n_frames, len(m) - 1)], 0)[a["episode"]]
    out["dist_to_go_m"] = d[m].astype(a["dist_to_go_m"].dtype)   # path left to the new final observation
    meta["counts"] = dict(meta.get("counts", {}), frames=int(m.sum()))
    meta["cast"] = {"from": os.path.basename(src), "snippet_frames": n_frames}
    dataset.save(dst, out, meta)
    return {"episodes": len(keep), "frames": int(m.sum())}


class Loop:
    def __init__(self, args: Args, cfg: dict, out: Path):
        self.args, self.c, self.out = args, cfg, out
        self.url, self.sim = args.lcm_url, None
        self.stages = json.loads((out / "stages.json").read_text()) if (out / "stages.json").exists() else {}

    def bus(self) -> str:
        """The bus with our sim daemon (started on first use)."""
        if not self.url:
            self.url = procs.private_url(6200, 700)
        if self.sim is None and not self.args.lcm_url:
            self.sim = procs.start_sim(self.url, sim_id=self.args.sim_id, envs=self.args.envs,
                                       threads=self.args.threads, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return self.url

    def close(self) -> None:
        procs.stop(self.sim)

    def stage(self, name: str, output: Path, fn) -> None:
        st = self.stages.setdefault(name, {"done": False, "wall_s": 0.0})
        if st["done"] and output.exists():
            st["last_run"] = "skipped"
            print(f"resteer: {name}: complete, skipped", file=sys.stderr)
            write_json(self.out / "stages.json", self.stages, sort_keys=False)   # pipeline order
            return
        print(f"resteer: {name}: running", file=sys.stderr)
        t0 = time.time()
        try:
            with contextlib.redirect_stdout(sys.stderr):     # our stdout: only the results table
                fn()
            if not output.exists():
                raise UserError(f"stage {name} finished without writing {output}")
            st.update(done=True, last_run="ran")
        finally:                                             # an interrupted stage's time counts too
            st["wall_s"] = round(st["wall_s"] + time.time() - t0, 1)
            write_json(self.out / "stages.json", self.stages, sort_keys=False)   # pipeline order

    def train(self, name: str, data: str, steps: int, init: str = "") -> Path:
        d = self.out / name
        ta = train_bc.Args(data=data, out=str(d), steps=steps, batch=self.c["batch"], hidden=self.c["hidden"],
                           layers=self.c["layers"], init=init, seed=self.c["seed"], ckpt_every=max(steps // 4, 1),
                           progress=sys.stderr.isatty(),
                           **(dict(lr=self.c["ft_lr"], warmup=min(200, steps // 5)) if init else
                              dict(warmup=min(500, steps // 5))))
        self.stage(name, d / "policy" / "config.json", lambda: train_bc.main(ta))   # train_bc resumes itself
        return d / "policy"

    def evaluate(self, label: str, ckpt: Path) -> None:
        d, c = self.out / f"eval_{label}", self.c

        def run():
            url = self.bus()
            sa, before = eval_policy(c, url, self.out, label)
            pol = srbc.start_policy(sa, str(ckpt), d / "policy.log", before)
            try:
                evaluate.main(evaluate.Args(out=str(d), quick=bool(c["eval_quick"]), sources=c["eval_sources"],
                                            targets=c["eval_targets"], switch_steps=c["eval_steps"],
                                            repeats=c["eval_repeats"] if label in FULL_REPEAT_LABELS else
                                            c["side_repeats"], step_limit=c["step_limit"], lcm_url=url,
                                            sims=self.args.sim_id, discover_s=1.0, give_up_s=300))
            finally:
                srbc.stop_policy(pol)
        self.stage(f"eval_{label}", d / "summary.json", run)

    def cmi(self, label: str, ckpt: Path) -> None:
        d = self.out / f"cmi_{label}"
        ca = cmi.Args(log=str(self.out / "states.lcmlog"), checkpoint=str(ckpt), steps=self.c["cmi_steps"],
                      samples=self.c["cmi_samples"], out=str(d), plots=label == "base",
                      low_fraction=self.c["cmi_low_fraction"] if label == "base" else 0.5)

        def run():
            if not (self.out / "states.lcmlog").exists():
                self.states_log()
            cmi.main(ca)
        self.stage(f"cmi_{label}", d / "weights.json", run)

    def states_log(self) -> None:
        """The first states_per_task demo episodes of every task, concatenated into one log."""
        events = []
        for task in sorted(p for p in (self.out / "demos").iterdir() if p.is_dir()):
            for f in sorted(task.glob("*.lcmlog.zst"))[:self.c["states_per_task"]]:
                events += [(e.utime, e.channel, e.data) for e in lcmlog.read(str(f))]
        lcmlog.write(str(self.out / "states.lcmlog"), events)


def figures(rows: list[dict], out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 3.6))
    for r in rows:
        ax.scatter(r["cmi"], r["s"]["steerability_score"])
        ax.annotate(r["name"], (r["cmi"], r["s"]["steerability_score"]), fontsize=7)
    ax.set_xlabel("mean normalized CMI (states log)")
    ax.set_ylabel("steerability (j != i)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "cmi_vs_steerability.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for r in rows:
        ks = r["s"]["switch_steps"]
        ax.plot(ks, [r["s"]["score_by_switch_step"][str(k)] for k in ks], marker="o", label=r["name"])
    ax.set_xlabel("switch step k")
    ax.set_ylabel("success of the new task (j != i)")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)
    plt.close(fig)


def report(loop: Loop, labels: list[str], link) -> str:
    """results.md: link(path) gives the relative link of a figure."""
    f = lambda x: "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"  # noqa: E731
    rows = []
    for lb in labels:
        s = json.loads((loop.out / f"eval_{lb}" / "summary.json").read_text())
        c = json.loads((loop.out / f"cmi_{lb}" / "cmi_summary.json").read_text())["overall"]["cmi_normalized"]
        # single-task success: the diagonal j == i at k = 0 (steer_scores.summarize), per task and its mean
        rows.append({"label": lb, "name": ROWS[lb], "s": s, "single": s.get("single_task_success"), "cmi": c})
    figures(rows, loop.out)
    r = pearson([x["cmi"] for x in rows], [x["s"]["steerability_score"] for x in rows])
    st, cfg = loop.stages, loop.c
    srbc_recipe = (f"SRBC recipe: init {cfg['srbc_init']}, demos : bridges : SRBC weights {cfg['srbc_weights']} "
                   f"({'per-dataset shares' if cfg['srbc_mix'] == 'share' else 'per frame'}), prefix "
                   f"{cfg['srbc_prefix']}, {cfg['srbc_rounds']} round(s) of {cfg['srbc_steps']} steps; training "
                   f"seed {cfg['seed']} (srbc seed {cfg['seed'] + 1})."
                   + (f" Every evaluation served with --lift-steps {cfg['lift_steps']}." if cfg["lift_steps"] else "")
                   + (f" The SRBC collection served with --lift-steps {cfg['collect_lift_steps']}."
                      if cfg["collect_lift_steps"] and cfg["srbc_policy"] == "serve" else "")
                   + (" Every evaluation but the base's served the base until the switch and its checkpoint after it "
                      "(--base-before-switch: plain rollouts are the base's)." if cfg["base_before_switch"] else ""))
    lines = [f"# ReSteer loop results ({cfg['preset']} preset)", "", srbc_recipe, "",
             "Reproduce (inside the netns wrapper, see the Makefile):", "", "```", command(loop.args), "```", "",
             "| checkpoint | steerability (j != i) | incl. j = i | single-task (j = i, k = 0) | CMI (mean normalized) "
             "| rollouts |", "|---|---|---|---|---|---|"]
    for x in rows:
        s = x["s"]
        lines.append(f"| {x['name']} | {f(s['steerability_score'])} ± {f(s['steerability_score_se'])} | "
                     f"{f(s['score_incl_same_task'])} ± {f(s['score_incl_same_task_se'])} | {f(x['single'])} | "
                     f"{f(x['cmi'])} | {s['num_rollouts']} |")
    if not cfg["eval_quick"] and cfg["side_repeats"] != cfg["eval_repeats"]:
        full = " and ".join(ROWS[x] for x in FULL_REPEAT_LABELS)
        lines += ["", f"Rollouts per cell: {cfg['eval_repeats']} for {full}, "
                  f"{cfg['side_repeats']} for the other checkpoints (same grid, same layout seeds)."]
    by = {x["label"]: x for x in rows}
    if "control" in by and "srbc" in by:
        rc, rs = (steer_scores.cell_rates(by[lb]["s"]) for lb in ("control", "srbc"))
        m, e, n = steer_scores.paired(rc, rs, lambda k: k[0] != k[1]) if rc and rs else (float("nan"),) * 2 + (0,)
        lines += ["", f"SRBC against the equal-steps control (SRBC's init fine-tuned as many steps on demos and "
                  f"bridges alone, no SRBC set): steerability **{m:+.3f} ± {f(e)}** (paired over {n} cells j != i); "
                  f"against {ROWS['steergen']} it also gains the extra fine-tune steps."]
    lines += ["", f"H2: Pearson r of CMI vs steerability over these {len(rows)} checkpoints: **{f(r)}** "
              f"([scatter]({link(loop.out / 'cmi_vs_steerability.png')}))", "",
              f"## Per source task and switch step ([curves]({link(loop.out / 'curves.png')}))", "",
              steer_scores.compare([x["s"] for x in rows], [x["name"] for x in rows]), "", "## Figures", ""]
    for x in rows:
        d = loop.out / f"eval_{x['label']}"
        lines.append(f"- {x['name']}: [heatmaps]({link(d / 'heatmap_grid.png')}), "
                     f"[curve]({link(d / 'score_by_switch_step.png')})")
    lines += ["", "## Wall time per stage", "", "| stage | wall time (s) |", "|---|---|"]
    lines += [f"| {n} | {v['wall_s']:.1f} |" for n, v in st.items()]
    lines += [f"| **total** | **{sum(v['wall_s'] for v in st.values()):.1f}** |", "",
              "Configuration: " + ", ".join(f"{k} {v}" for k, v in sorted(cfg.items())), ""]
    return "\n".join(lines)


def main(args: Args) -> int:
    cfg = resolve(args)
    extra_demo_sets(cfg["extra_demos"])     # a bad spec fails before anything runs
    out = Path(args.out or f"runs/resteer_{args.preset}")
    out.mkdir(parents=True, exist_ok=True)
    saved = json.loads((out / "config.json").read_text()) if (out / "config.json").exists() else None
    if saved is not None:
        saved = {**{k: cfg[k] if v is None else v(saved) if callable(v) else v for k, v in LATER_KEYS.items()},
                 **saved}
        if saved != cfg:
            diff = ", ".join(f"{k} {saved.get(k)} there, {cfg.get(k)} here" for k in sorted(set(saved) | set(cfg))
                             if saved.get(k) != cfg.get(k))
            raise UserError(f"{out} holds a ReSteer run with another configuration ({diff}); use another --out "
                            "or its values")
    write_json(out / "config.json", cfg)
    loop, c = Loop(args, cfg, out), cfg
    demos, sg = out / "demos.rsd.zst", out / "steergen"
    try:
        def demos_stage():
            collect_demos.main(collect_demos.Args(out=str(out / "demos"), per_task=c["per_task"], tasks=c["tasks"],
                                                  lcm_url=loop.bus(), sim_id=args.sim_id))
            sets = [str(out / "demos")]
            for i, (task, n, seed_base, expert_seed) in enumerate(extra_demo_sets(c["extra_demos"])):
                sets.append(str(out / f"demos_extra{i}"))
                collect_demos.main(collect_demos.Args(out=sets[-1], per_task=n, tasks=task, seed_base=seed_base,
                                                      expert_seed=expert_seed, lcm_url=loop.bus(), sim_id=args.sim_id))
            log_to_dataset.main(log_to_dataset.Args(inputs=sets, out=str(demos), only_success=True))
        loop.stage("demos", demos, demos_stage)
        ckpt = {"base": loop.train("base", str(demos), c["base_steps"])}
        loop.evaluate("base", ckpt["base"])
        loop.cmi("base", ckpt["base"])

        def bridges(d: Path, select: str):
            steergen.main(steergen.Args(demos=str(demos), out=str(d), steps=f"0:50:{c['sg_stride']}",
                                        demo_pairs=c["sg_demo_pairs"], follow_target=True, select=select,
                                        tuples=str(out / "cmi_base" / "low_cmi.json"), lcm_url=loop.bus(),
                                        sim_id=args.sim_id))
        loop.stage("steergen", sg / "steergen.rsd.zst", lambda: bridges(sg, "cmi"))
        data = f"{demos}:1,{sg / 'steergen.rsd.zst'}:3"
        ckpt["steergen"] = loop.train("ft_steergen", data, c["ft_steps"], str(ckpt["base"]))
        loop.evaluate("steergen", ckpt["steergen"])
        loop.cmi("steergen", ckpt["steergen"])
        sa, last = srbc_args(c, out, args.sim_id), srbc_round(c, out)

        def srbc_stage():
            try:
                srbc.main(srbc.Args(**{**asdict(sa), "lcm_url": loop.bus()}))
            except UserError as e:     # nothing in the band, or no success: say what to widen
                raise UserError(f"srbc: {e} (widen --srbc-band, e.g. 0:1, or raise --srbc-max-rollouts)") from None
        loop.stage("srbc", last / "round.json", srbc_stage)
        ckpt["srbc"] = last / "ckpt" / "policy"
        loop.evaluate("srbc", ckpt["srbc"])
        loop.cmi("srbc", ckpt["srbc"])
        if c["steps_control"]:
            ca, ctl = control_args(c, out), out / "ft_control"
            loop.stage("ft_control", ctl / "policy" / "config.json", lambda: srbc.finetune(ca, ca.init, None, ctl))
            ckpt["control"] = ctl / "policy"
            loop.evaluate("control", ckpt["control"])
            loop.cmi("control", ckpt["control"])
        cast = out / "cast.rsd.zst"
        loop.stage("cast_data", cast, lambda: print(json.dumps(first_snippet(
            str(sg / "steergen.rsd.zst"), str(cast), c["snippet_frames"]))))
        ckpt["cast"] = loop.train("ft_cast", f"{demos}:1,{cast}:3", c["ft_steps"], str(ckpt["base"]))
        loop.evaluate("cast", ckpt["cast"])
        loop.cmi("cast", ckpt["cast"])
        if c["sg_random"]:        # H3: the same bridges, a random subset of the CMI subset's size
            rnd = out / "steergen_random"

            def random_subset():   # the finished bridges are shared (hard-linked logs): only the selection differs
                (rnd / "logs").mkdir(parents=True, exist_ok=True)
                for p in sorted((sg / "logs").glob("*.lcmlog.zst")):
                    if not (rnd / "logs" / p.name).exists():
                        os.link(p, rnd / "logs" / p.name)
                m = json.loads((sg / "manifest.json").read_text())
                m["config"]["out"] = str(rnd)
                write_json(rnd / "manifest.json", m)
                bridges(rnd, "random")
            loop.stage("steergen_random", rnd / "steergen.rsd.zst", random_subset)
            ckpt["steergen_random"] = loop.train("ft_steergen_random", f"{demos}:1,{rnd / 'steergen.rsd.zst'}:3",
                                                 c["ft_steps"], str(ckpt["base"]))
            loop.evaluate("steergen_random", ckpt["steergen_random"])
            loop.cmi("steergen_random", ckpt["steergen_random"])
    finally:
        loop.close()
    labels = list(ckpt)
    md = report(loop, labels, lambda p: os.path.relpath(p, out))
    lcmlog.write_atomic(str(out / "results.md"), md.encode())
    if args.write_docs:     # docs/results/resteer_<preset>.md + its figures, beside the curated docs/results.md
        docs = ROOT / "docs" / "results"
        figs = docs / f"resteer_{args.preset}"
        figs.mkdir(parents=True, exist_ok=True)

        def link(p: Path) -> str:
            q = figs / ("_".join(p.relative_to(out).parts))
            shutil.copyfile(p, q)
            return os.path.relpath(q, docs)
        lcmlog.write_atomic(str(docs / f"resteer_{args.preset}.md"), report(loop, labels, link).encode())
    print(md)
    print(f"resteer: {out / 'results.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
