r"""Behaviour cloning of the flow-matching chunk policy (policy/model.py) on dataset files.

    .venv/bin/python tools/train_bc.py --data data/demos.rsd.zst --out ckpt/base
    .venv/bin/python tools/train_bc.py --data data/demos.rsd.zst:1,runs/steergen.rsd.zst:3 \
        --init ckpt/base/policy --steps 8000 --out ckpt/steergen           # fine-tune

Co-training: --data is PATH[:WEIGHT],... (weight 1 if omitted). Every training example is an
i.i.d. draw in which frame f of dataset i has probability w_i / sum_j (w_j N_j) (N_j = frames of
dataset j), so dataset i's total share is w_i N_i / sum_j w_j N_j: a weight is a per-frame
multiplier, not a per-dataset share. --mix share makes the weights per-dataset shares instead:
dataset i is drawn with probability w_i / sum_j w_j whatever its size. Target of frame s: actions s..s+9 of its episode; past the
episode end the chunk is padded (--pad hold: zero motion, the last gripper command kept; --pad
repeat: the last action repeated). AdamW, linear warm-up then cosine decay to lr*min_lr_ratio,
EMA of the weights (saved as the policy). Deterministic: torch.manual_seed(seed) for the init,
a numpy Generator(seed) for frames, noise and flow times, fixed torch threads.
--out DIR gets DIR/policy (the EMA policy, model.load-able; rewritten at every checkpoint, so a run is
finished when it prints its summary line, not when DIR/policy appears), DIR/state-<step> (weights, EMA,
AdamW moments, RNG state, loss history; npz + json, atomic) every --ckpt-every steps and at the
end, DIR/loss.csv and DIR/loss.png. Re-running the same command resumes from the newest state
and ends with weights identical to an uninterrupted run; a different configuration is refused.
--init CKPT fine-tunes: the run starts from that policy's weights and keeps its vocabulary and
observation/action normalization (so step 0 is exactly that policy); the checkpoint's path and
weight hash are recorded in the new policy's config ("init"); its size must be given (--hidden).
--switch-steps N adds one input: 1 while the instruction changed (at a step > 0) fewer than N steps ago
(policy/model.py switch_feature; a frame's instruction step is its episode's first step, so bridges and
SRBC sets, which start at their switch, have it on for N frames, demonstrations never); an --init without
it gets a zero-weight input column (step 0 is still that policy), normalised with the training mix's stats.
--switch-weight X draws the frames with it on X times as often as the rest of their dataset (the
dataset's share is kept): the first frames after a switch are the ones that must learn to react.
Each training set's path, sha256, frames and weight go into the config ("datasets"), with "oracle"
when the set was made with one (steer_scores.dataset_oracle: SteerGen's bridges are simulator state),
so results stay labelled after the file moves.
stdout: one JSON summary line; stderr: progress and diagnostics.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

import cli
import dataset
import lcmlog
import png
import steer_scores
from policy import model as pm

STATE_FORMAT, STATE_VERSION = "resteer-bc-state", 1
RUNTIME = ("out", "stop_at", "ckpt_every", "progress")   # do not change the result


@dataclass
class Args:
    data: str = ""              # dataset files with co-training weights: a.rsd.zst:1,b.rsd.zst:3
    mix: str = "frame"          # frame: a weight multiplies each frame's probability; share: weights are per-dataset shares
    out: str = ""               # output directory (policy/, state-*/, loss.csv, loss.png)
    steps: int = 28000          # optimizer steps (~13 min at 1 thread on the 2-core box)
    batch: int = 256            # examples per step
    lr: float = 3e-4            # peak learning rate
    min_lr_ratio: float = 0.1   # final learning rate / peak of the cosine schedule
    warmup: int = 500           # linear warm-up steps
    weight_decay: float = 1e-4  # AdamW weight decay
    ema: float = 0.999          # EMA decay of the saved weights
    t_dist: str = "beta"        # flow time distribution: beta (pi0, favours noisy t) or uniform
    pad: str = "hold"           # chunk padding past the episode end: hold or repeat
    hidden: int = 256           # velocity MLP width
    layers: int = 3             # velocity MLP hidden layers
    joint_vel: bool = False     # also observe the arm joint velocities (tried: lower loss but worse closed loop, 0.41 vs 0.56)
    act_norm: bool = True       # normalise each action dimension to zero mean / unit std
    switch_steps: int = 0       # > 0: the policy also sees whether the instruction changed fewer than this many steps ago (ModelConfig.switch_steps; a frame's instruction step is its episode's first step); an --init without it gets a zero input column
    switch_data: str = ""       # with --switch-steps: 0-based indices (in --data order) of the datasets whose switches set the feature, e.g. "4" ("" = all; the others' frames get 0)
    switch_weight: float = 1.0  # with --switch-steps: a frame with the feature on is this many times as likely as the other frames of its dataset (the dataset's share is kept)
    init: str = ""              # fine-tune: start from this policy checkpoint (its weights, vocabulary, normalization; --hidden/--layers must be its size)
    seed: int = 0               # seed of the init, frame order, noise and flow times
    threads: int = 1            # torch threads (part of the result: fixed for determinism)
    ckpt_every: int = 1000      # steps between resumable checkpoints
    stop_at: int = 0            # checkpoint and stop after this step (0: run to --steps)
    progress: bool = True       # progress bar on stderr

    def check(self) -> None:
        if not self.out:
            raise cli.UserError("--out is required")
        cli.out_dir("--out", self.out)
        for path, _ in parse_data(self.data):
            cli.in_file("--data", path)
        cli.choice("--t-dist", self.t_dist, ("beta", "uniform"))
        cli.choice("--pad", self.pad, ("hold", "repeat"))
        cli.choice("--mix", self.mix, ("frame", "share"))
        for name in ("steps", "batch", "hidden", "layers", "ckpt_every", "lr"):
            cli.positive("--" + name.replace("_", "-"), getattr(self, name))
        cli.in_range("--threads", self.threads, 1, 256)
        for name in ("warmup", "weight_decay", "seed", "stop_at"):
            cli.nonneg("--" + name.replace("_", "-"), getattr(self, name))
        cli.in_range("--min-lr-ratio", self.min_lr_ratio, 0, 1)
        cli.in_range("--ema", self.ema, 0, 1)
        cli.in_range("--switch-steps", self.switch_steps, 0, 1000)
        cli.in_range("--switch-weight", self.switch_weight, 0.01, 1000)
        if self.switch_weight != 1 and not self.switch_steps:
            raise cli.UserError("--switch-weight needs --switch-steps")
        n = len(parse_data(self.data))
        if self.switch_data and (not self.switch_steps or any(i not in range(n) for i in switch_sets(self.switch_data))):
            raise cli.UserError(f"--switch-data {self.switch_data!r}: needs --switch-steps and indices 0..{n - 1} of --data")
        if self.init:
            cli.checkpoint("--init", self.init)


def parse_data(spec: str) -> list[tuple[str, float]]:
    out = []
    for item in filter(None, (s.strip() for s in spec.split(","))):
        path, _, w = item.rpartition(":") if ":" in item else (item, "", "1")
        try:
            weight = float(w)
        except ValueError:
            raise cli.UserError(f"--data {item!r}: weight {w!r} is not a number") from None
        if not (math.isfinite(weight) and weight >= 0):
            raise cli.UserError(f"--data {item!r}: weight must be finite and >= 0")
        out.append((path, weight))
    if not out:
        raise cli.UserError("--data is required (PATH[:WEIGHT],...)")
    if sum(w for _, w in out) <= 0:
        raise cli.UserError("--data: all weights are 0")
    return out


def frame_probabilities(sizes, weights) -> np.ndarray:
    """Per-dataset probability of ONE frame: w_i / sum_j (w_j N_j)."""
    n, w = np.asarray(sizes, np.float64), np.asarray(weights, np.float64)
    return w / float(np.sum(w * n))


def apply_mix(infos: list[dict], mix: str) -> None:
    """--mix share: record each dataset's share w_i / sum w and the per-frame weight that gives it."""
    if mix == "share":
        total = sum(d["weight"] for d in infos)
        for d in infos:
            d["share"], d["frame_weight"] = d["weight"] / total, d["weight"] / total / d["frames"]


def frame_weight(info: dict) -> float:
    """A dataset's per-frame weight: its --data weight, or with --mix share the one giving its share."""
    return info.get("frame_weight", info["weight"])


def chunk_index(episode: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, horizon) frame indices of each chunk clipped to the episode end, and a mask of the
    padded entries. Frames of an episode must be contiguous."""
    n = len(episode)
    starts = np.r_[0, np.nonzero(np.diff(episode))[0] + 1]
    if len(np.unique(episode)) != len(starts):
        raise ValueError("frames of an episode are not contiguous")
    last = np.repeat(np.r_[starts[1:], n] - 1, np.diff(np.r_[starts, n]))
    raw = np.arange(n)[:, None] + np.arange(horizon)[None]
    return np.minimum(raw, last[:, None]), raw > last[:, None]


def switch_sets(spec: str) -> list[int]:
    """--switch-data's dataset indices ("" = none listed; UserError if not integers)."""
    try:
        return [int(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise cli.UserError(f"--switch-data {spec!r}: comma-separated dataset indices, e.g. 4") from None


def load_data(specs, horizon: int, joint_vel: bool = False, switch_steps: int = 0, switch_only=None):
    """Concatenated training arrays of all datasets plus per-dataset info. Datasets of 8-D
    (joint-velocity) actions also get the joint positions as features (ModelConfig.joint_pos);
    switch_steps > 0 appends pm.switch_feature, a frame's instruction step being its episode's first
    step (bridges and SRBC sets start at their switch; demonstrations at 0). switch_only: the indices
    of the datasets whose switches count (None = all); the others' frames get 0."""
    feats, acts, cidx, pads, texts, frame_text, infos = [], [], [], [], [], [], []
    off = 0
    for n_set, (path, w) in enumerate(specs):
        try:
            a, meta = dataset.load(path)
            with open(path, "rb") as f:
                digest = hashlib.sha256(f.read()).hexdigest()
        except (OSError, ValueError) as e:
            raise cli.UserError(f"{path}: {e}") from None
        tasks, tid = meta.get("task_instructions", []), a["task_id"].astype(np.int64)
        if tid.min() < 0 or tid.max() >= len(tasks) or not all(tasks[t] for t in np.unique(tid)):
            raise cli.UserError(f"{path}: frames with a task id without an instruction")
        try:
            f = pm.features(a, optional=joint_vel, joint_pos=a["action"].shape[1] == 8)
            if switch_steps:
                counted = "episode_step_start" in a and (switch_only is None or n_set in switch_only)
                start = a["episode_step_start"][a["episode"]] if counted else np.zeros(len(f))
                f = np.concatenate([f, pm.switch_feature(a["step"], start, switch_steps)], axis=1)
            ci, pad = chunk_index(a["episode"], horizon)
        except ValueError as e:
            raise cli.UserError(f"{path}: {e}") from None
        for s in tasks:
            if s and s not in texts:
                texts.append(s)
        feats.append(f)
        acts.append(a["action"].astype(np.float32))
        cidx.append(ci + off)
        pads.append(pad)
        frame_text.append(np.array([texts.index(s) if s else -1 for s in tasks])[tid])
        infos.append({"path": path, "sha256": digest, "frames": len(f), "weight": w,
                      "episodes": int(len(np.unique(a["episode"])))})
        oracle = steer_scores.dataset_oracle(path, meta)    # kept with the checkpoint: the file may move
        if oracle:
            infos[-1]["oracle"] = oracle
        off += len(f)
    if len({x.shape[1] for x in feats}) > 1 or len({x.shape[1] for x in acts}) > 1:
        raise cli.UserError("datasets have different observation or action layouts (feature sizes "
                            f"{[x.shape[1] for x in feats]}, action sizes {[x.shape[1] for x in acts]})")
    cat = np.concatenate
    return cat(feats), cat(acts), cat(cidx), cat(pads), texts, cat(frame_text), infos


class Sampler:
    """i.i.d. frames: dataset i with probability w_i N_i / sum w_j N_j, then uniform in it, or, for
    a dataset given per-frame weights (within), in proportion to them."""

    def __init__(self, infos, within=None):
        n = np.array([d["frames"] for d in infos], np.float64)
        share = frame_probabilities(n, [frame_weight(d) for d in infos]) * n
        self.cdf, self.n = np.cumsum(share), n.astype(np.int64)
        self.off = np.r_[0, np.cumsum(self.n)[:-1]]
        self.within = [None if w is None else np.cumsum(w / w.sum()) for w in (within or [None] * len(n))]

    def __call__(self, rng: np.random.Generator, b: int) -> np.ndarray:
        d = np.minimum(np.searchsorted(self.cdf, rng.random(b) * self.cdf[-1], side="right"),
                       len(self.n) - 1)
        u = rng.random(b)
        i = np.minimum((u * self.n[d]).astype(np.int64), self.n[d] - 1)
        for k, c in enumerate(self.within):
            if c is not None:      # the same draw, through that dataset's weights
                m = d == k
                i[m] = np.minimum(np.searchsorted(c, u[m], side="right"), self.n[k] - 1)
        return self.off[d] + i


def switch_emphasis(feats, infos, weight: float):
    """Sampler's per-frame weights: weight on frames whose switch feature (the last column) is on,
    1 elsewhere, for the datasets that have such frames (None for the others, and for weight 1)."""
    if weight == 1:
        return None
    off, out = np.r_[0, np.cumsum([d["frames"] for d in infos])], []
    for k in range(len(infos)):
        on = feats[off[k]:off[k + 1], -1] > 0.5
        out.append(np.where(on, weight, 1.0) if on.any() else None)
    return out


def with_switch_input(base: pm.FlowPolicy, switch_steps: int, mean: float, std: float) -> pm.FlowPolicy:
    """base with one more input feature (pm.switch_feature) whose weights are zero: the same policy
    as base at step 0 whatever the feature's value. The feature is normalised with the training mix's
    mean and std (as a policy trained from scratch would be), so its weights learn at the pace of the others."""
    cfg = dataclasses.replace(base.cfg, obs_dim=base.cfg.obs_dim + 1, switch_steps=switch_steps)
    pol = pm.FlowPolicy(cfg, base.vocab, base.instructions, np.r_[base.obs_mean.numpy(), mean],
                        np.r_[base.obs_std.numpy(), std], base.info, base.act_mean, base.act_std)
    sd = base.state_dict()
    w = sd["obs_enc.0.weight"]
    sd["obs_enc.0.weight"] = torch.cat([w, torch.zeros(w.shape[0], 1, dtype=w.dtype)], dim=1)
    pol.load_state_dict(sd)
    return pol


def lr_at(step: int, a: Args) -> float:
    """Learning rate of (0-based) step: linear warm-up, cosine decay to lr * min_lr_ratio."""
    if step < a.warmup:
        return a.lr * (step + 1) / a.warmup
    p = (step - a.warmup) / max(1, a.steps - a.warmup)
    lo = a.lr * a.min_lr_ratio
    return lo + 0.5 * (a.lr - lo) * (1 + math.cos(math.pi * min(1.0, p)))


def plot(path: str, losses: np.ndarray) -> None:
    """A tiny log-scale line plot of the loss curve (tools/png.py)."""
    h, w, m = 240, 480, 10
    img = np.full((h, w, 3), 255, np.uint8)
    img[h - m, m:w - m] = img[m:h - m, m] = 160
    y = np.log10(np.maximum(losses, 1e-8))
    if len(y) < 2:
        return lcmlog.write_atomic(path, png.encode(img))
    xs = np.linspace(m, w - m - 1, 4 * (w - 2 * m))
    ys = np.interp(xs, np.linspace(m, w - m - 1, len(y)), y)
    lo, hi = ys.min(), max(ys.max(), ys.min() + 1e-6)
    py = (h - m - 1 - (ys - lo) / (hi - lo) * (h - 2 * m - 1)).astype(int)
    img[py, xs.astype(int)] = (200, 30, 30)
    lcmlog.write_atomic(path, png.encode(img))


def save_state(out, step, a, pol, ema, opt, rng, losses, wall, infos, init_info=None) -> None:
    arr = {}
    for i, (k, p) in enumerate(pol.named_parameters()):
        st = opt.state.get(p, {})
        arr["p/" + k], arr["ema/" + k] = p.detach().numpy(), ema[k].numpy()
        if st:
            arr["m/" + k], arr["v/" + k] = st["exp_avg"].numpy(), st["exp_avg_sq"].numpy()
    arr["losses"] = np.asarray(losses, np.float64)
    buf = io.BytesIO()
    np.savez(buf, **arr)
    adam_step = [float(opt.state[p]["step"]) for p in pol.parameters() if p in opt.state]
    cfg = {"format": STATE_FORMAT, "format_version": STATE_VERSION, "step": step,
           "train": {k: v for k, v in asdict(a).items() if k not in RUNTIME},
           "datasets": infos, "rng": rng.bit_generator.state, "adam_step": adam_step,
           "wall_s": wall, "init": init_info}
    pm.save_dir(os.path.join(out, f"state-{step:08d}"), {"state.npz": buf.getvalue()}, cfg)
    for d in sorted(Path(out).glob("state-*"))[:-1]:         # keep the newest only
        shutil.rmtree(d, ignore_errors=True)
    pol_ema = pm.FlowPolicy(pol.cfg, pol.vocab, pol.instructions, pol.obs_mean, pol.obs_std,
                            {"train": cfg["train"], "datasets": infos, "step": step,
                             **({"init": init_info} if init_info else {})},
                            pol.act_mean, pol.act_std)
    pol_ema.load_state_dict(ema)
    pol_ema.save(os.path.join(out, "policy"))
    k = 50
    rows = ["step,loss,lr"] + [f"{min(i + k, len(losses))},{np.mean(losses[i:i + k]):.6g},"
                               f"{lr_at(min(i + k, len(losses)) - 1, a):.6g}"
                               for i in range(0, len(losses), k)]
    lcmlog.write_atomic(os.path.join(out, "loss.csv"), ("\n".join(rows) + "\n").encode())
    plot(os.path.join(out, "loss.png"), np.array([np.mean(losses[i:i + k])
                                                  for i in range(0, len(losses), k)]))


def main(a: Args) -> int:
    if not a.out:
        raise cli.UserError("--out is required")
    if a.t_dist not in ("beta", "uniform") or a.pad not in ("hold", "repeat") or a.mix not in ("frame", "share"):
        raise cli.UserError("--t-dist must be beta|uniform, --pad hold|repeat and --mix frame|share")
    if min(a.steps, a.batch, a.ckpt_every, a.threads) < 1 or a.warmup < 0:
        raise cli.UserError("--steps, --batch, --ckpt-every and --threads must be >= 1")
    torch.set_num_threads(a.threads)
    torch.use_deterministic_algorithms(True)
    specs = parse_data(a.data)
    if a.switch_steps and a.joint_vel:
        raise cli.UserError("--switch-steps and --joint-vel: one at a time (both are trailing features)")
    cfg0 = pm.ModelConfig(hidden=a.hidden, layers=a.layers, switch_steps=a.switch_steps)
    feats, acts, cidx, pads, texts, ftext, infos = load_data(specs, cfg0.horizon, a.joint_vel, a.switch_steps,
                                                             switch_sets(a.switch_data) if a.switch_data else None)
    apply_mix(infos, a.mix)
    sampler = Sampler(infos, switch_emphasis(feats, infos, a.switch_weight) if a.switch_steps else None)
    probs = frame_probabilities([d["frames"] for d in infos], [frame_weight(d) for d in infos])
    wf = np.repeat(probs, [d["frames"] for d in infos])[:, None]    # stats of the training mix
    mean = (wf * feats).sum(0) / wf.sum()
    std = np.sqrt((wf * (feats - mean) ** 2).sum(0) / wf.sum())
    cfg0.obs_dim = feats.shape[1]
    cfg0.action_dim, cfg0.joint_pos = acts.shape[1], acts.shape[1] == 8
    if a.act_norm:       # per-dimension action stats of the training mix
        amean = (wf * acts).sum(0) / wf.sum()
        astd = np.sqrt((wf * (acts - amean) ** 2).sum(0) / wf.sum())
    else:
        amean, astd = np.zeros(acts.shape[1]), np.ones(acts.shape[1])
    torch.manual_seed(a.seed)
    init_info = None
    if a.init:      # fine-tune: the start policy's weights AND normalization, so step 0 is that policy
        init_dir = cli.checkpoint("--init", a.init)    # a run directory means its policy/
        base = cli.load_policy(a.init, "--init")
        try:
            with open(os.path.join(init_dir, pm.WEIGHTS), "rb") as f:
                init_info = {"path": init_dir, "sha256": hashlib.sha256(f.read()).hexdigest(),
                             "step": base.info.get("step")}
        except OSError as e:
            raise cli.UserError(f"--init: {e}") from None
        if a.switch_steps and not base.cfg.switch_steps:
            base = with_switch_input(base, a.switch_steps, float(mean[-1]), float(std[-1]))
        elif base.cfg.switch_steps != a.switch_steps:
            raise cli.UserError(f"--init {a.init} has switch_steps {base.cfg.switch_steps}: --switch-steps "
                                f"{base.cfg.switch_steps} (a fine-tune keeps it)")
        if base.cfg.obs_dim != feats.shape[1] or base.cfg.action_dim != acts.shape[1] or \
                (base.cfg.hidden, base.cfg.layers) != (a.hidden, a.layers):
            raise cli.UserError(f"--init {a.init}: obs_dim {base.cfg.obs_dim}, hidden {base.cfg.hidden}, "
                                f"layers {base.cfg.layers} do not match this run ({feats.shape[1]}, "
                                f"{a.hidden}, {a.layers}); a fine-tune keeps the size: --hidden {base.cfg.hidden} "
                                f"--layers {base.cfg.layers}")
        try:
            base.tokenize(texts)
        except pm.UnknownInstruction as e:
            raise cli.UserError(f"--init {a.init}: {e}") from None
        pol = pm.FlowPolicy(base.cfg, base.vocab, texts, base.obs_mean, base.obs_std, None,
                            base.act_mean, base.act_std)
        pol.load_state_dict(base.state_dict())
    else:
        pol = pm.FlowPolicy(cfg0, pm.build_vocab(texts), texts, mean, std, None, amean, astd)
    tokens = torch.from_numpy(pol.tokenize(texts))
    obs_n = pol.normalize(feats)
    opt = torch.optim.AdamW(pol.parameters(), lr=a.lr, weight_decay=a.weight_decay, foreach=False)
    ema = {k: v.detach().clone() for k, v in pol.state_dict().items()}
    rng, step, losses, wall = np.random.default_rng(a.seed), 0, [], 0.0
    train = {k: v for k, v in asdict(a).items() if k not in RUNTIME}
    states = sorted(Path(a.out).glob("state-*"))
    if states:
        try:
            scfg, files = pm.read_dir(str(states[-1]), STATE_FORMAT, STATE_VERSION)
        except pm.CheckpointError as e:
            raise cli.UserError(f"cannot resume: {e}") from None
        defaults = asdict(Args())     # a state saved before an option existed ran with its default
        diff = sorted(k for k in set(train) | set(scfg["train"])
                      if train.get(k) != scfg["train"].get(k, defaults.get(k)))
        same = [{k: v for k, v in d.items() if k not in ("path", "oracle")} for d in scfg["datasets"]] == \
            [{k: v for k, v in d.items() if k not in ("path", "oracle")} for d in infos]
        same = same and (scfg.get("init") or {}).get("sha256") == (init_info or {}).get("sha256")
        if diff or not same:
            raise cli.UserError(f"{a.out} holds a run with another configuration "
                                f"({', '.join(diff) or 'datasets'} differ); use a new --out")
        z = files["state.npz"]
        with torch.no_grad():
            for k, p in pol.named_parameters():
                p.copy_(torch.from_numpy(z["p/" + k]))
                ema[k] = torch.from_numpy(z["ema/" + k].copy())
                if "m/" + k in z:
                    opt.state[p] = {"step": torch.tensor(scfg["adam_step"][0]),
                                    "exp_avg": torch.from_numpy(z["m/" + k].copy()),
                                    "exp_avg_sq": torch.from_numpy(z["v/" + k].copy())}
        rng.bit_generator.state = scfg["rng"]
        step, losses, wall = scfg["step"], z["losses"].tolist(), scfg["wall_s"]
        print(f"resuming {a.out} at step {step}", file=sys.stderr)
    stop = [False]
    old_handler = None
    if threading.current_thread() is threading.main_thread():
        old_handler = signal.signal(signal.SIGINT, lambda *_: stop.__setitem__(0, True))
    end = min(a.steps, a.stop_at) if a.stop_at > 0 else a.steps
    t0, s0, last_print = time.time(), step, 0.0
    prog = cli.Progress()
    hz = cfg0.horizon * cfg0.action_dim
    try:
        while step < end and not stop[0]:
            idx = sampler(rng, a.batch)
            x1 = acts[cidx[idx]]
            if a.pad == "hold":
                x1[..., :cfg0.action_dim - 1][pads[idx]] = 0.0      # zero motion, gripper kept
            x1 = pol.normalize_actions(torch.from_numpy(x1.reshape(a.batch, hz)))
            x0 = torch.from_numpy(rng.standard_normal((a.batch, hz), np.float32))
            t = (0.999 * (1 - rng.beta(1.5, 1.0, a.batch)) if a.t_dist == "beta"
                 else rng.random(a.batch))
            for g in opt.param_groups:
                g["lr"] = lr_at(step, a)
            loss = pol.loss(obs_n[idx], tokens[ftext[idx]], x1, x0,
                            torch.from_numpy(t.astype(np.float32)))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            d = min(a.ema, (1 + step) / (10 + step))
            with torch.no_grad():
                for k, v in pol.state_dict().items():
                    ema[k].mul_(d).add_(v, alpha=1 - d)
            losses.append(float(loss.detach()))
            now = time.time()
            if a.progress and (now - last_print > 0.5 or step == end):
                last_print, rate = now, (step - s0) / max(now - t0, 1e-9)
                bar = "#" * int(30 * step / a.steps)
                prog(f"[{bar:<30}] {step}/{a.steps} loss {np.mean(losses[-50:]):.4f} "
                     f"{rate:.1f} steps/s eta {(end - step) / max(rate, 1e-9):.0f}s")
            if step % a.ckpt_every == 0 or step == end or stop[0]:
                save_state(a.out, step, a, pol, ema, opt, rng, losses,
                           wall + time.time() - t0, infos, init_info)
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGINT, old_handler)
        if a.progress:
            prog.done()
    if stop[0]:
        raise KeyboardInterrupt
    wall += time.time() - t0
    print(json.dumps({"steps": step, "final_loss": float(np.mean(losses[-50:])) if losses else None,
                      "wall_time_s": round(wall, 2), "steps_per_s_this_run":
                      round((step - s0) / max(time.time() - t0, 1e-9), 2),
                      "frames": {d["path"]: d["frames"] for d in infos},
                      "params": pol.num_params(), "policy": os.path.join(a.out, "policy")}))
    return 0


if __name__ == "__main__":
    cli.run(main, Args, __doc__)
