"""CMI scorer: I(A;L|s) at the switch steps of logged or live episodes, low-CMI tuples, weights.

    .venv/bin/python tools/cmi.py --log runs/session.lcmlog --checkpoint ckpt/base --out results/cmi
    lcm-logplayer -s 5 runs/session.lcmlog & .venv/bin/python tools/cmi.py --listen --checkpoint ckpt/base
    .venv/bin/python tools/serve_policy.py --checkpoint ckpt/base &   # then sample through the bus:
    .venv/bin/python tools/cmi.py --listen --via-bus --instructions-from ckpt/base --idle-s 30
    .venv/bin/python tools/cmi.py --log runs/session.lcmlog --policy my_module:MyPolicy --out results/cmi_mine

States: the first observation (RESTEER_OBS) of each switch step (--steps) of each episode
(sim_id, env_id, episode_id); re-publishes of a step are ignored; the source task is that
observation's task_index. At each state, --samples chunks for each task instruction
(RESTEER_SIM_INFO's list, else the checkpoint's), sampled in-process (--checkpoint, or --policy
module:Class: your Python policy's sample(obs, n, seed), tools/policy_api.py, docs/own_policy.md) or by
action_sample_request_t (--via-bus); seeded from (--seed, layout seed, step), so a log read
directly, replayed onto the bus, or live give the same numbers. Chunks -> --feature ->
--estimator (tools/cmi_estimators.py, docs/cmi.md). Writes <out>/cmi_states.jsonl (+ .csv),
cmi_summary.json, low_cmi.json, weights.json, heatmaps; a markdown table on stdout.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
import time
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

import cli
import cmi_estimators as ce
import lcmlog
from cli import UserError
from simbus import OBS, SAMPLE_REPLY, SAMPLE_REQUEST, SIM_INFO, Bus, now_us

from resteer import action_sample_reply_t, action_sample_request_t, observation_t, sim_info_t

FORMAT_VERSION = 1


@dataclass
class Args:
    log: str = ""                 # read observations from this .lcmlog / .lcmlog.zst
    listen: bool = False          # take observations live from the bus (or from lcm-logplayer)
    lcm_url: str = ""             # LCM provider for --listen / --via-bus ("" = LCM default)
    checkpoint: str = ""          # sample in-process from this policy checkpoint directory
    via_bus: bool = False         # sample through RESTEER_SAMPLE_REQUEST (tools/serve_policy.py)
    policy: str = ""              # sample in-process from your Python policy: module:Class or path/to/file.py:Class (its sample(); docs/own_policy.md)
    policy_kwargs: str = ""       # --policy: the class's keyword arguments as a JSON object ("" = none)
    instructions_from: str = ""   # checkpoint dir whose instruction list to use if no SIM_INFO
    steps: str = "0:100:5"        # switch steps as start:stop:stride
    samples: int = 32             # chunks per instruction and state (N)
    noise_scale: float = 1.0      # flow's initial noise x this (in-process; rollouts: serve_policy.py default 0.5)
    seed: int = 0                 # sampling seeds derive from (seed, layout seed, step)
    feature: str = "endpoint"     # endpoint | endpoint_grip | first_action | flat
    estimator: str = "loo_shared"  # loo_shared | loo_fixed | paper
    low_fraction: float = 0.5     # low-CMI selection keeps this fraction per source task
    out: str = "results/cmi"      # output directory
    max_states: int = 0           # --listen: stop after this many states (0 = no limit)
    idle_s: float = 10.0          # --listen: stop after this many seconds without a new state
    info_wait_s: float = 2.0      # --listen: wait this long for RESTEER_SIM_INFO before falling back
    request_timeout_s: float = 30.0  # --via-bus: wait this long for each sample reply
    threads: int = 1              # torch threads for in-process sampling
    plots: bool = True            # write heatmaps (per episode, and a grid per source task)

    def check(self) -> None:
        if bool(self.log) == self.listen:
            raise UserError("give exactly one state source: --log FILE or --listen")
        check_sampler(self)
        if self.log:
            cli.in_file("--log", self.log)
        if self.checkpoint:
            cli.checkpoint("--checkpoint", self.checkpoint)
        if self.instructions_from:
            cli.checkpoint("--instructions-from", self.instructions_from)
        cli.slice_steps("--steps", self.steps)
        cli.choice("--feature", self.feature, ce.FEATURES)
        cli.choice("--estimator", self.estimator, ce.ESTIMATORS)
        cli.in_range("--samples", self.samples, 2, 4096)   # the policy's sample-request limit
        check_noise_scale(self)
        cli.nonneg("--seed", self.seed)
        if not 0 < self.low_fraction <= 1:
            raise UserError(f"--low-fraction must be in (0, 1], got {self.low_fraction}")
        cli.nonneg("--max-states", self.max_states)
        cli.positive("--idle-s", self.idle_s)
        cli.nonneg("--info-wait-s", self.info_wait_s)
        cli.positive("--request-timeout-s", self.request_timeout_s)
        cli.in_range("--threads", self.threads, 1, 256)
        cli.out_dir("--out", self.out)


def check_sampler(args: Args) -> None:
    if bool(args.checkpoint) + bool(args.via_bus) + bool(args.policy) != 1:
        raise UserError("give exactly one sampler: --checkpoint DIR, --policy module:Class or --via-bus")
    if args.policy:
        import policy_api
        policy_api.parse_spec(args.policy)
        policy_api.parse_kwargs(args.policy_kwargs)


def check_noise_scale(args: Args) -> None:
    cli.nonneg("--noise-scale", args.noise_scale)
    if not math.isfinite(args.noise_scale):
        raise UserError(f"--noise-scale must be finite, got {args.noise_scale}")
    # action_sample_request_t carries no noise scale and tools/serve_policy.py answers sample
    # requests at noise 1: a scaled request cannot be honoured over the bus
    if args.policy and args.noise_scale != 1.0:
        raise UserError(f"--noise-scale {args.noise_scale}: a --policy samples with its own noise (sample(obs, n, seed))")
    if args.via_bus and args.noise_scale != 1.0:
        raise UserError(f"--noise-scale {args.noise_scale} needs in-process sampling (--checkpoint): "
                        "action_sample_request_t has no noise-scale field and tools/serve_policy.py "
                        "answers sample requests at noise 1")


def state_seed(seed: int, o) -> int:
    base = o.layout_seed if o.layout_seed >= 0 else o.episode_id
    return zlib.crc32(f"cmi|{seed}|{base}|{o.step}".encode()) & 0x7FFFFFFF


def instructions_of(ckpt: str) -> list[str]:
    try:
        return list(json.loads(Path(cli.checkpoint("--instructions-from", ckpt), "config.json").read_text())
                    ["instructions"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UserError(f"cannot read instructions from {ckpt}/config.json: {e}") from None


class Sampler:
    """(L, N, horizon, 7) chunks at one observation, in-process or over the bus."""

    def __init__(self, args: Args, bus: Bus | None):
        self.args, self.bus, self.replies, self.next_id = args, bus, {}, int(now_us() % 10**9)
        if args.via_bus:
            bus.subscribe(SAMPLE_REPLY, action_sample_reply_t,
                          lambda ch, r: self.replies.__setitem__(r.request_id, r), queue_capacity=100)
        elif args.policy:
            from serve_policy import PythonBackend
            self.backend = PythonBackend(args)   # the openpi LIBERO keys; no camera frames from a log: no image keys
        else:
            from serve_policy import LocalBackend
            self.backend = LocalBackend(args.checkpoint, args.threads)

    def __call__(self, o, instructions: list[str], seed: int) -> np.ndarray:
        n = self.args.samples
        if not self.args.via_bus:
            try:
                if self.args.noise_scale == 1.0:     # bit-identical to the unscaled sampler
                    return self.backend.samples(o, instructions, n, seed)
                return self.scaled(o, instructions, n, seed)
            except ValueError as e:
                raise UserError(f"sampling failed: {e}") from None
        r = action_sample_request_t()
        self.next_id += 1
        r.utime, r.requester, r.request_id, r.observation = now_us(), "cmi", self.next_id, o
        r.n_instructions, r.instructions, r.n_samples, r.seed = len(instructions), instructions, n, seed
        self.bus.publish(SAMPLE_REQUEST, r)
        t_end = time.time() + self.args.request_timeout_s
        while r.request_id not in self.replies:
            if time.time() > t_end:
                raise UserError(f"no reply to sample request {r.request_id} on {SAMPLE_REPLY} within "
                                f"{self.args.request_timeout_s} s (is tools/serve_policy.py on this bus?)")
            self.bus.handle(0.05)
        rep = self.replies.pop(r.request_id)
        if rep.error:
            raise UserError(f"policy {rep.responder} could not sample: {rep.error}")
        return np.asarray(rep.actions, np.float32).reshape(rep.n_instructions, rep.n_samples,
                                                          rep.horizon, rep.dim)

    def scaled(self, o, instructions: list[str], n: int, seed: int) -> np.ndarray:
        """LocalBackend.samples with the flow's initial noise x noise_scale: the same draw that
        model.sample(seed=seed) makes (one generator seeded with `seed`, shape (L, n, H*A)),
        scaled, as LocalBackend.chunks does for rollouts."""
        b, torch = self.backend, self.backend.torch
        feats = np.repeat(b.features([o]), len(instructions), axis=0)
        tokens = b.model.tokenize(instructions)
        h, a = b.shape
        g = torch.Generator().manual_seed(int(seed))
        noise = torch.randn(len(instructions), n, h * a, generator=g) * self.args.noise_scale
        return b.model.sample(feats, tokens, n=n, noise=noise)


class States:
    """Collects the first observation of each (sim, env, episode, switch step)."""

    def __init__(self, steps: set):
        self.steps, self.seen, self.queue, self.info = steps, set(), [], None

    def on_obs(self, ch, o) -> None:
        key = (o.sim_id, o.env_id, o.episode_id, o.step)
        if o.step in self.steps and key not in self.seen:
            self.seen.add(key)
            self.queue.append(o)

    def on_info(self, ch, i) -> None:
        if self.info is None:
            self.info = list(i.task_instructions)


def sample_and_estimate(o, instructions, sampler, args: Args) -> tuple:
    """(chunks, estimate, state seed, sampling s, estimating s) at one observation."""
    seed = state_seed(args.seed, o)
    t0 = time.perf_counter()
    chunks = sampler(o, instructions, seed)
    t1 = time.perf_counter()
    est = ce.estimate(ce.reduce(chunks, args.feature), args.estimator)
    return chunks, est, seed, t1 - t0, time.perf_counter() - t1


def score(o, instructions, sampler, args: Args) -> dict:
    _, est, seed, ts, te = sample_and_estimate(o, instructions, sampler, args)
    rec = {"sim_id": o.sim_id, "env_id": o.env_id, "episode_id": o.episode_id,
           "layout_seed": o.layout_seed, "source": o.task_index, "source_instruction": o.instruction,
           "step": o.step, "seed": seed}
    rec.update({k: est[k] for k in ("H_pooled", "H_cond", "H_cond_per_instruction",
                                     "cmi_per_instruction", "cmi", "cmi_normalized")})
    rec["cmi_normalized_entropy"] = est.get("cmi_normalized_entropy")   # I / H(A|s); None if H <= 0
    rec["cmi_over_H_pooled"] = est.get("cmi_over_H_pooled")
    rec["bandwidth"] = est.get("bandwidth")
    return rec, ts, te


def collect(args: Args, states: States, bus: Bus | None):
    """Yields observations to score and the instruction list (fixed at the first state)."""
    if args.log:
        try:
            for ev in lcmlog.read(args.log):
                try:
                    if ev.channel == OBS:
                        states.on_obs(ev.channel, observation_t.decode(ev.data))
                    elif ev.channel == SIM_INFO:
                        states.on_info(ev.channel, sim_info_t.decode(ev.data))
                except Exception as e:  # a wrong-type or damaged message: count, go on
                    print(f"warning: {ev.channel}: cannot decode event {ev.eventnum}: {e}", file=sys.stderr)
        except lcmlog.LogDamage as e:
            print(f"warning: {e}", file=sys.stderr)
        except OSError as e:
            raise UserError(f"cannot read {args.log}: {e}") from None
        yield from states.queue
        return
    t_start = last = time.time()
    n = 0
    while not (args.max_states and n >= args.max_states):
        if states.queue and (states.info or time.time() - t_start > args.info_wait_s):
            n += 1
            yield states.queue.pop(0)
            last = time.time()
            continue
        if time.time() - last > args.idle_s:
            break
        bus.handle(0.05)


def summarize(recs: list[dict], instructions: list[str], args: Args) -> tuple[dict, list, dict]:
    n_l = len(instructions)
    m = lambda xs: float(np.mean(xs)) if len(xs) else None  # noqa: E731

    def ent(rs):   # mean I / H(A|s) over the states where it is defined (H(A|s) > 0), and the rest
        v = [r["cmi_normalized_entropy"] for r in rs if r.get("cmi_normalized_entropy") is not None]
        return {"cmi_normalized_entropy": m(v), "cmi_normalized_entropy_undefined": len(rs) - len(v)}
    cells = [{"source": r["source"], "target": t, "step": r["step"], "episode_id": r["episode_id"],
              "layout_seed": r["layout_seed"], "sim_id": r["sim_id"], "env_id": r["env_id"],
              "cmi": r["cmi_per_instruction"][t]} for r in recs for t in range(n_l)]
    cross = [c for c in cells if c["target"] != c["source"]]
    per_src = {}
    for s in sorted({r["source"] for r in recs}):
        rs = [r for r in recs if r["source"] == s]
        per_src[str(s)] = {"instruction": instructions[s] if 0 <= s < n_l else None, "states": len(rs),
                           "cmi": m([r["cmi"] for r in rs]), "cmi_normalized": m([r["cmi_normalized"] for r in rs]),
                           **ent(rs),
                           "cell_mean_incl_same_task": m([c["cmi"] for c in cells if c["source"] == s]),
                           "cell_mean_excl_same_task": m([c["cmi"] for c in cross if c["source"] == s])}
    per_step = {str(k): {"cmi": m([r["cmi"] for r in recs if r["step"] == k]),
                         "cell_mean_excl_same_task": m([c["cmi"] for c in cross if c["step"] == k])}
                for k in sorted({r["step"] for r in recs})}
    per_tgt = {str(t): {"instruction": instructions[t], "cell_mean_excl_same_task":
                        m([c["cmi"] for c in cross if c["target"] == t])} for t in range(n_l)}
    low = []
    for s in sorted({c["source"] for c in cross}):
        cs = sorted((c for c in cross if c["source"] == s),
                    key=lambda c: (c["cmi"], c["sim_id"], c["env_id"], c["episode_id"], c["step"], c["target"]))
        low += cs[:math.ceil(args.low_fraction * len(cs))]
    cmis = np.maximum([c["cmi"] for c in cross], 0.0) if cross else np.zeros(0)
    tau = float(np.median(cmis)) if cmis.size and np.median(cmis) > 0 else \
        (float(cmis.mean()) if cmis.size and cmis.mean() > 0 else 1.0)
    state_cmi = {(r["sim_id"], r["env_id"], r["episode_id"], r["step"]): r["cmi"] for r in recs}
    w = np.exp(-cmis / tau)
    w_state = np.exp(-np.array([state_cmi[(c["sim_id"], c["env_id"], c["episode_id"], c["step"])]
                                for c in cross]) / tau) if cross else np.zeros(0)
    weights = [dict(c, w=float(a), q=float(a / w.sum()), q_state=float(b / w_state.sum()))
               for c, a, b in zip(cross, w, w_state)]
    summary = {"per_source_task": per_src, "per_step": per_step, "per_target": per_tgt,
               "overall": {"states": len(recs), "cmi": m([r["cmi"] for r in recs]),
                           "cmi_normalized": m([r["cmi_normalized"] for r in recs]), **ent(recs),
                           "cell_mean_incl_same_task": m([c["cmi"] for c in cells]),
                           "cell_mean_excl_same_task": m([c["cmi"] for c in cross])}}
    return summary, low, {"shaping": "g(c) = exp(-max(c, 0) / tau)", "tau": tau, "cells": weights}


def plots(recs, low, instructions, out: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    lows = {(c["sim_id"], c["env_id"], c["episode_id"], c["step"], c["target"]) for c in low}
    eps = sorted({(r["sim_id"], r["env_id"], r["episode_id"]) for r in recs})
    for ep in eps:
        rs = sorted((r for r in recs if (r["sim_id"], r["env_id"], r["episode_id"]) == ep), key=lambda r: r["step"])
        mat = np.array([r["cmi_per_instruction"] for r in rs]).T
        fig, ax = plt.subplots(figsize=(4.5 + 0.3 * len(rs), 4))
        fig.colorbar(ax.imshow(mat, cmap="viridis", aspect="auto"), ax=ax, label="CMI(s, l), nats")
        for x, r in enumerate(rs):
            for t in range(len(instructions)):
                if (*ep, r["step"], t) in lows:
                    ax.add_patch(plt.Rectangle((x - .5, t - .5), 1, 1, fill=False, ec="deepskyblue", lw=1.5))
        ax.add_patch(plt.Rectangle((-.5, rs[0]["source"] - .5), len(rs), 1, fill=False, ec="red", lw=1))
        ax.set_xticks(range(len(rs)), [str(r["step"]) for r in rs], fontsize=6)
        ax.set_yticks(range(len(instructions)), instructions, fontsize=5)
        ax.set_xlabel("step")
        ax.set_title(f"{ep[0]}/{ep[1]} episode {ep[2]}, source task {rs[0]['source']} (red)\n"
                     f"blue boxes: low-CMI tuples", fontsize=7)
        fig.tight_layout()
        fig.savefig(os.path.join(out, f"heatmap_{ep[0]}_{ep[1]}_{ep[2]}.png"), dpi=100)
        plt.close(fig)
    srcs = sorted({r["source"] for r in recs})
    steps = sorted({r["step"] for r in recs})
    cols = min(5, len(srcs))
    fig, axes = plt.subplots(math.ceil(len(srcs) / cols), cols, figsize=(4 * cols, 3.2 * math.ceil(len(srcs) / cols)),
                             squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, s in zip(axes.ravel(), srcs):
        ax.axis("on")
        mat = np.array([[np.mean([r["cmi_per_instruction"][t] for r in recs if r["source"] == s and r["step"] == k] or [np.nan])
                         for k in steps] for t in range(len(instructions))])
        ax.imshow(mat, cmap="viridis", aspect="auto")
        ax.set_title(f"source task {s}: mean CMI(s, l)", fontsize=8)
        ax.set_xticks(range(len(steps)), [str(k) for k in steps], fontsize=5)
        ax.set_yticks(range(len(instructions)), [str(t) for t in range(len(instructions))], fontsize=5)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "heatmap_grid.png"), dpi=90)
    plt.close(fig)


def write_json(path: str, obj) -> None:
    lcmlog.write_atomic(path, (json.dumps(obj, indent=1, allow_nan=False) + "\n").encode())


def main(args: Args) -> int:
    if bool(args.log) == args.listen:
        raise UserError("give exactly one state source: --log FILE or --listen")
    check_sampler(args)
    if args.feature not in ce.FEATURES or args.estimator not in ce.ESTIMATORS:
        raise UserError(f"--feature one of {ce.FEATURES}, --estimator one of {ce.ESTIMATORS}")
    if args.samples < 2:
        raise UserError("--samples must be >= 2")
    check_noise_scale(args)
    steps = set(cli.slice_steps("--steps", args.steps))
    bus = Bus(args.lcm_url) if (args.listen or args.via_bus) else None
    fb_src = args.instructions_from or args.checkpoint
    fallback = instructions_of(fb_src) if args.instructions_from else None
    states = States(steps)
    if args.listen:
        bus.subscribe(OBS, observation_t, states.on_obs)
        bus.subscribe(SIM_INFO, sim_info_t, states.on_info, queue_capacity=100)
    sampler = Sampler(args, bus)
    config = dict(asdict(args), format_version=FORMAT_VERSION)
    recs, instructions, t_sample, t_est = [], None, 0.0, 0.0
    for o in collect(args, states, bus):
        if instructions is None:
            instructions = states.info or fallback or (instructions_of(fb_src) if fb_src else None)
            if not instructions:
                raise UserError("no RESTEER_SIM_INFO seen: give --instructions-from CHECKPOINT_DIR")
            config["instructions"] = instructions
            config["instructions_source"] = "sim_info" if states.info else fb_src
        rec, ts, te = score(o, instructions, sampler, args)
        recs.append(rec)
        t_sample, t_est = t_sample + ts, t_est + te
        print(f"cmi: state {len(recs)} {o.sim_id}/{o.env_id} episode {o.episode_id} step {o.step} "
              f"task {o.task_index}: cmi {rec['cmi']:.3f} (sample {ts:.2f} s, estimate {te:.3f} s)", file=sys.stderr)
    if not recs:
        raise UserError("no observations at the requested steps" + (f" in {args.log}" if args.log else " on the bus"))
    recs.sort(key=lambda r: (r["sim_id"], r["env_id"], r["episode_id"], r["step"]))
    summary, low, weights = summarize(recs, instructions, args)
    os.makedirs(args.out, exist_ok=True)
    head = {"type": "header", "format": "resteer-cmi-states", "format_version": FORMAT_VERSION, "config": config}
    lcmlog.write_atomic(os.path.join(args.out, "cmi_states.jsonl"), "".join(
        json.dumps(x, allow_nan=False) + "\n" for x in [head] + [dict(type="state", **r) for r in recs]).encode())
    buf = io.StringIO()
    buf.write(f"# format: resteer-cmi-states-csv {FORMAT_VERSION}\n# config: {json.dumps(config)}\n")
    cols = [k for k in recs[0] if not isinstance(recs[0][k], list)]
    wr = csv.writer(buf)
    wr.writerow(cols + [f"cmi_{t}" for t in range(len(instructions))] + [f"H_cond_{t}" for t in range(len(instructions))])
    for r in recs:
        wr.writerow([r[k] for k in cols] + r["cmi_per_instruction"] + r["H_cond_per_instruction"])
    lcmlog.write_atomic(os.path.join(args.out, "cmi_states.csv"), buf.getvalue().encode())
    meta = {"format_version": FORMAT_VERSION, "config": config}
    write_json(os.path.join(args.out, "cmi_summary.json"), dict(format="resteer-cmi-summary", **meta, **summary,
               timing_s={"sampling": t_sample, "estimating": t_est}))
    write_json(os.path.join(args.out, "low_cmi.json"), dict(format="resteer-low-cmi", **meta, tuples=low))
    write_json(os.path.join(args.out, "weights.json"), dict(format="resteer-cmi-weights", **meta, **weights))
    if args.plots:
        plots(recs, low, instructions, args.out)
    f = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
    print("| source task | states | CMI | ÷ log L | ÷ H(A|s) | mean CMI(s, l), l != source |\n"
          "|---|---|---|---|---|---|")
    for s, v in summary["per_source_task"].items():
        und = f" ({v['cmi_normalized_entropy_undefined']} undef.)" if v["cmi_normalized_entropy_undefined"] else ""
        print(f"| {s} {v['instruction']} | {v['states']} | {f(v['cmi'])} | {f(v['cmi_normalized'])} | "
              f"{f(v['cmi_normalized_entropy'])}{und} | {f(v['cell_mean_excl_same_task'])} |")
    print(f"cmi: {len(recs)} states, {len(low)} low-CMI tuples -> {args.out} "
          f"(sampling {t_sample:.1f} s, estimating {t_est:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
