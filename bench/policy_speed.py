"""Inference latency of the flow-matching chunk policy (policy/model.py) on the CPU.

    .venv/bin/python bench/policy_speed.py --threads 1            # random init, default size
    .venv/bin/python bench/policy_speed.py --checkpoint ckpt/base/policy --threads 2

Measures policy.sample (features normalisation, FiLM, 10 Euler steps, clipping) for:
batch 1 (one chunk for one state), batch 32 (one chunk per state for 32 states) and 320 chunks
for one state (10 instructions x 32 samples, one batched call: the CMI scorer's request).
Median and 90th percentile over --repeats calls after --warmup calls. Other processes share
the CPU, so numbers are noisy: compare medians from the same machine and moment.
stdout: a markdown table; stderr: the model size.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

import waypoints
import cli
from policy import model as pm

TASKS = list(waypoints.TASKS.values())  # the scene's instructions, by task index


@dataclass
class Args:
    checkpoint: str = ""     # policy checkpoint directory (default: random init, default size)
    threads: int = 1         # torch.set_num_threads
    repeats: int = 50        # timed calls per case
    warmup: int = 5          # untimed calls per case

    def check(self) -> None:
        if self.checkpoint:
            cli.checkpoint("--checkpoint", self.checkpoint)
        cli.in_range("--threads", self.threads, 1, 256)
        cli.positive("--repeats", self.repeats)
        cli.nonneg("--warmup", self.warmup)


def timed(fn, repeats: int, warmup: int) -> tuple[float, float]:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)) * 1e3, float(np.percentile(ts, 90)) * 1e3


def main(a: Args) -> int:
    if a.threads < 1 or a.repeats < 1:
        raise cli.UserError("--threads and --repeats must be >= 1")
    torch.set_num_threads(a.threads)
    if a.checkpoint:
        pol = cli.load_policy(a.checkpoint)   # a run directory means its policy/
    else:
        torch.manual_seed(0)
        cfg = pm.ModelConfig()
        pol = pm.FlowPolicy(cfg, pm.build_vocab(TASKS), TASKS, np.zeros(cfg.obs_dim),
                            np.ones(cfg.obs_dim)).eval()
    tasks = pol.instructions[:10]
    print(f"model: {pol.num_params()} parameters, hidden {pol.cfg.hidden} x {pol.cfg.layers}, "
          f"{pol.cfg.flow_steps} Euler steps, {a.threads} thread(s)", file=sys.stderr)
    rng = np.random.default_rng(0)
    state = (pol.obs_mean.numpy() + rng.normal(size=(32, pol.cfg.obs_dim)) * pol.obs_std.numpy()
             ).astype(np.float32)
    tok = pol.tokenize([tasks[i % len(tasks)] for i in range(32)])
    tok10 = pol.tokenize(tasks)
    one10 = np.repeat(state[:1], len(tasks), 0)
    cases = [("batch 1 (1 chunk)", 1, lambda: pol.sample(state[:1], tok[:1], 1, seed=1)),
             ("batch 32 (1 chunk per state)", 32, lambda: pol.sample(state, tok, 1, seed=1)),
             (f"{len(tasks)} instructions x 32 samples, 1 state", 32 * len(tasks),
              lambda: pol.sample(one10, tok10, 32, seed=1))]
    print(f"| case ({a.threads} thread(s)) | chunks | median ms | p90 ms | chunks/s |")
    print("|---|---:|---:|---:|---:|")
    for name, n, fn in cases:
        med, p90 = timed(fn, a.repeats, a.warmup)
        print(f"| {name} | {n} | {med:.2f} | {p90:.2f} | {n / med * 1e3:.0f} |")
    return 0


if __name__ == "__main__":
    cli.run(main, Args, __doc__)
