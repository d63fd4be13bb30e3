"""Steerability of several policy checkpoints side by side (quick protocol): the README's main job.

    make demo     # = .venv/bin/python tools/compare_policies.py (bundled base vs ReSteer checkpoints)
    .venv/bin/python tools/compare_policies.py --checkpoints ckpt/base/policy,ckpt/resteer/policy \\
        --labels base,ReSteer --out runs/demo > comparison.md

Starts a private sim daemon (or uses the sims on --lcm-url), then for each checkpoint starts
tools/serve_policy.py on the same bus, runs tools/evaluate.py (--quick by default: k in {0, 20,
40, 60, 80} x all source/target pairs, 500 rollouts) into <out>/<label>/ and stops the policy.
Each evaluation resumes where it stopped (its rollouts.jsonl), so an interrupted demo continues.
stdout: the comparison table (tools/steer_scores.py compare: scores, standard errors,
paired differences to the first checkpoint ± SE over their common cells; "LABEL [oracle]" and a
footnote for a checkpoint trained on oracle data, steer_scores.oracle_of). Figures:
<out>/<label>/heatmap_*.png, curve, grid; <out>/score_by_switch_step.png: every checkpoint's curve.
--shard I/N evaluates only shard I of each grid (its own private sim and policy; --private-port keeps
shards on one host apart) and prints no table: join the shards with tools/merge_eval.py (docs/scale.md).
"""
from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cli
import evaluate
import lcmlog
import procs
import seeds
import shards
import steer_scores
from cli import UserError


@dataclass
class Args:
    checkpoints: str = "ckpt/base/policy,ckpt/resteer/policy"   # comma list of policy checkpoints
    labels: str = "base,ReSteer"   # one label per checkpoint (output sub-directories, table columns)
    out: str = "runs/demo"         # output directory
    quick: bool = True             # quick grid (else the full protocol, ~20,000 rollouts per checkpoint)
    single_task: int = 0           # instead of a grid: this many plain rollouts (k = 0) per task
    noise_scale: float = -1.0      # policy sampling noise scale (-1: serve_policy.py's default)
    lift_steps: int = 0            # serve_policy.py --lift-steps: a fixed lift for this many steps after each switch (0 = off)
    switched_checkpoints: str = ""  # comma list paired with --checkpoints: serve_policy.py --switched-checkpoint of each ("" or empty entries = none)
    envs: int = 16                 # envs of the private sim daemon
    threads: int = 2               # physics threads of the private sim daemon
    lcm_url: str = ""              # use the sims on this bus ("" = start a private daemon)
    seed: int = 0                  # evaluation seed (layouts)
    sources: str = "all"           # source tasks to evaluate (comma list of indices, or all)
    targets: str = "all"           # target tasks to evaluate (comma list of indices, or all)
    shard: str = ""                # I/N: evaluate only shard I of N of each grid (tools/shards.py); join with tools/merge_eval.py
    private_port: int = 0          # UDP port of the private bus (0 = one from this process id); distinct per shard on one host

    def check(self) -> None:
        ckpts, labels = self.checkpoints.split(","), self.labels.split(",")
        if len(ckpts) != len(labels) or not all(ckpts + labels):
            raise UserError(f"--checkpoints ({len(ckpts)}) and --labels ({len(labels)}) must pair up")
        if len(set(labels)) != len(labels):
            raise UserError(f"--labels {self.labels}: labels must differ")
        for c in ckpts:
            cli.checkpoint("--checkpoints", c)
        switched = switched_list(self.switched_checkpoints, len(ckpts))
        for c in switched:
            if c:
                cli.checkpoint("--switched-checkpoints", c)
        cli.out_dir("--out", self.out)
        if self.noise_scale != -1:
            cli.nonneg("--noise-scale", self.noise_scale)
        cli.in_range("--envs", self.envs, 1, 4096)
        cli.in_range("--threads", self.threads, 1, 256)
        cli.in_range("--single-task", self.single_task, 0, 100)
        cli.in_range("--lift-steps", self.lift_steps, 0, 40)
        cli.in_range("--seed", self.seed, 0, seeds.MAX_ROLLOUT_SEED)   # evaluate's layout namespace
        cli.task_list("--sources", self.sources)
        cli.task_list("--targets", self.targets)
        shards.parse("--shard", self.shard)
        if self.private_port:
            cli.in_range("--private-port", self.private_port, 1024, 65535)


def switched_list(spec: str, n: int) -> list[str]:
    """--switched-checkpoints: one entry per checkpoint ("" = that one answers throughout)."""
    if not spec:
        return [""] * n
    out = spec.split(",")
    if len(out) != n:
        raise UserError(f"--switched-checkpoints ({len(out)}) and --checkpoints ({n}) must pair up "
                        "(an empty entry: no switched checkpoint for that one)")
    return out


def wait_policy(proc: subprocess.Popen, log: Path, timeout_s: float = 180.0) -> None:
    """Until the policy process says it is serving (or dies)."""
    t_end = time.time() + timeout_s
    while time.time() < t_end:
        if proc.poll() is not None:
            tail = log.read_text().strip().splitlines()[-1:] if log.exists() else []
            raise UserError(f"the policy process exited ({proc.returncode}): {' '.join(tail)}")
        if log.exists() and "serving" in log.read_text():
            return
        time.sleep(0.2)
    raise UserError(f"the policy process did not start within {timeout_s:.0f} s (see {log})")


def main(args: Args) -> int:
    ckpts = [c for c in args.checkpoints.split(",") if c]
    labels = [x for x in args.labels.split(",") if x]
    if len(ckpts) != len(labels) or not ckpts:
        raise UserError(f"--checkpoints ({len(ckpts)}) and --labels ({len(labels)}) must pair up")
    for c in ckpts:
        cli.checkpoint("--checkpoints", c)   # serve_policy.py resolves a run directory to its policy/ too
    switched = switched_list(args.switched_checkpoints, len(ckpts))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    url, sim = args.lcm_url, None
    sim_id = "demo" if not args.shard else "demo-shard" + args.shard.split("/")[0]
    if not url:   # a private multicast port, never routed off the host (ttl=0)
        url = (f"udpm://239.255.76.67:{args.private_port}?ttl=0" if args.private_port
               else procs.private_url(7000, 900))
        sim = procs.start_sim(url, sim_id=sim_id, envs=args.envs, threads=args.threads, stderr=subprocess.DEVNULL)
    summaries = []
    try:
        for ckpt, label, after in zip(ckpts, labels, switched):
            d = out / label
            d.mkdir(parents=True, exist_ok=True)
            log = d / "policy.log"
            extra = ["--noise-scale", args.noise_scale] if args.noise_scale >= 0 else []
            extra += ["--lift-steps", args.lift_steps] if args.lift_steps else []
            extra += ["--switched-checkpoint", after] if after else []
            with open(log, "w") as lf:
                pol = procs.start_policy(url, ckpt, gather_ms=10, extra=extra, stdout=subprocess.DEVNULL, stderr=lf)
            try:
                wait_policy(pol, log)
                print(f"compare: evaluating {label} ({ckpt})", file=sys.stderr)
                with contextlib.redirect_stdout(sys.stderr):   # stdout: only the comparison
                    evaluate.main(evaluate.Args(out=str(d), quick=args.quick and not args.single_task,
                                                single_task=args.single_task, lcm_url=url, seed=args.seed,
                                                sims=sim_id if sim else "", sources=args.sources,
                                                targets=args.targets, shard=args.shard, give_up_s=300))   # our own sim and policy: a dead one is an error
            finally:
                procs.stop(pol)
            summaries.append(json.loads((d / "summary.json").read_text()))
    finally:
        procs.stop(sim)
    if args.shard:   # a shard's summaries are partial: no comparison until tools/merge_eval.py has joined them
        print(f"compare: shard {args.shard} done: {', '.join(str(out / x) for x in labels)}; join the shards with "
              f"tools/merge_eval.py", file=sys.stderr)
        return 0
    oracles = [steer_scores.served_oracle(cli.checkpoint("--checkpoints", c), a) for c, a in zip(ckpts, switched)]
    rates = [steer_scores.cell_rates(s, str(out / x / "summary.json")) for s, x in zip(summaries, labels)]
    shown, notes = steer_scores.oracle_labels(labels, oracles)
    for s, x, lab in zip(summaries, labels, shown):   # evaluate.py drew them without the [oracle] label
        if lab != x:
            steer_scores.plots(s, str(out / x), label=lab)
    steer_scores.plot_curves(list(zip(shown, summaries, rates)), str(out / "score_by_switch_step.png"),
                             footnote="\n".join(notes))
    table = steer_scores.compare(summaries, labels, rates, oracles)
    lcmlog.write_atomic(str(out / "comparison.md"), (table + "\n").encode())
    print(table)
    print(f"compare: figures in {', '.join(str(out / x) for x in labels)}; all curves: "
          f"{out / 'score_by_switch_step.png'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
