"""A small language-conditioned flow-matching policy over low-dimensional observations.

    .venv/bin/python -c 'from policy import model; p = model.load("ckpt/base/policy"); print(p.instructions)'

Observation -> `features()` (one function for dataset frames and live observation_t batches):
eef_pos 3, eef_quat 4 (w >= 0), gripper_opening_m 1, gripper_command 1, object_pose n_obj x 7
(quaternions w >= 0), fixture positions n_fix x 3, fixture_joint_pos n_fj, object and fixture
positions relative to the eef -> 71 values for libero_goal (+ 7 optional joint velocities, off by
default in training); a joint-velocity policy (droid_kitchen, 8-D actions, cfg.joint_pos) also
observes the 7 arm joint positions (appended after those, before the optional ones); normalised with
the checkpoint's mean/std (std floored at STD_FLOOR) and clipped to +-CLIP.
Action head: flow matching as in pi0. x0 ~ N(0, I) over a 10 x 7 chunk, x_t = (1-t) x0 + t x1,
the network predicts the velocity x1 - x0; sampling integrates it from t=0 to 1 with 10 Euler
steps, un-normalises per action dimension (mean/std of the training actions) and clips to
[-1, 1]. n samples per state come from one batched call.
Velocity MLP: [x_t, time embedding, observation embedding] -> hidden layers, each followed by
FiLM (h * (1 + gamma_l) + beta_l) from the instruction: lower-case whitespace words -> learned
embeddings, mean-pooled -> MLP -> (gamma_l, beta_l) for every layer. A word outside the training
vocabulary raises UnknownInstruction naming the word and listing the known instructions.
Checkpoint directory: config.json (format, version, model config, vocabulary, instructions,
normalisation stats, training info, sha256 of the weights) + weights.npz (float32 arrays only,
loaded with allow_pickle=False). Written to a temp directory and renamed into place.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

FORMAT = "resteer-policy"
FORMAT_VERSION = 1
CONFIG, WEIGHTS = "config.json", "weights.npz"
STD_FLOOR = 1e-2   # m / rad / unit quaternion: features varying less than this are not amplified
ACT_STD_FLOOR = 1e-2  # action units: dimensions varying less than this are not amplified
CLIP = 10.0        # normalised features are clipped to +-CLIP standard deviations


class CheckpointError(ValueError):
    """A checkpoint directory that is missing, corrupt or of another format/version."""


class UnknownInstruction(ValueError):
    """An instruction with a word the policy never saw in training."""


@dataclass
class ModelConfig:
    obs_dim: int = 71        # feature vector length (features())
    horizon: int = 10        # actions per chunk
    action_dim: int = 7      # OSC_POSE action size (8: DROID joint velocities + gripper position)
    joint_pos: bool = False  # the features include the arm joint positions (joint-velocity policies)
    hidden: int = 256        # width of the velocity MLP
    layers: int = 3          # hidden layers of the velocity MLP (each FiLM-modulated)
    obs_hidden: int = 256    # width of the observation encoder
    word_dim: int = 64       # word embedding size
    lang_hidden: int = 256   # width of the instruction encoder MLP
    time_dim: int = 64       # sinusoidal time embedding size
    flow_steps: int = 10     # Euler steps at sampling time
    switch_steps: int = 0    # > 0: one more feature (the last), 1 while the instruction changed fewer than this many steps ago (switch_feature)


# ---------------------------------------------------------------------------- features
def _canon(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) wxyz with w >= 0 (q and -q are the same rotation)."""
    return np.where(q[..., :1] < 0, -q, q)


FEATURE_KEYS = ("eef_pos", "eef_quat", "gripper_opening_m", "gripper_command", "object_pose", "fixture_pose",
                "fixture_joint_pos")
OPTIONAL_KEYS = ("joint_vel",)   # appended after the base features when present (and non-empty)


def features(obs: dict, optional: bool = True, joint_pos: bool = False) -> np.ndarray:
    """(B, D) float32 features from a dict of arrays with a leading batch axis (or none).

    Keys: eef_pos (B,3), eef_quat (B,4 wxyz), gripper_opening_m (B,), gripper_command (B,) (the last
    gripper command, -1 open / +1 close), object_pose (B,n,7), fixture_pose (B,m,7), fixture_joint_pos
    (B,k); with `joint_pos` also joint_pos (B, 7), rad. Besides the absolute values, object and fixture positions relative to the end-effector are
    included (what a reaching motion depends on). With `optional` the arm joint velocities
    (joint_vel (B, 7), rad/s: how fast the expert is moving, which a single pose does not show) are
    appended at the end when the dict has them; a policy trained without them ignores the trailing
    columns (FlowPolicy.normalize). Raises ValueError on missing keys, inconsistent
    shapes or non-finite values (naming the field and the first bad row)."""
    base = FEATURE_KEYS + (("joint_pos",) if joint_pos else ())
    missing = [k for k in base if k not in obs]
    if missing:
        raise ValueError(f"observation lacks {', '.join(missing)}")
    keys = base + tuple(k for k in OPTIONAL_KEYS
                                if optional and k in obs and np.asarray(obs[k]).size > 0)
    a = {k: np.asarray(obs[k], np.float64) for k in keys}
    if a["eef_pos"].ndim == 1:                       # a single observation
        a = {k: v[None] for k, v in a.items()}
    b = a["eef_pos"].shape[0]
    for k, v in a.items():
        if v.shape[0] != b:
            raise ValueError(f"{k}: batch size {v.shape[0]}, eef_pos has {b}")
        bad = ~np.isfinite(v.reshape(b, -1)).all(axis=1)
        if bad.any():
            raise ValueError(f"non-finite {k} in observation row {int(np.argmax(bad))} "
                             f"({int(bad.sum())} of {b} rows)")
    eef = a["eef_pos"].reshape(b, 1, 3)
    obj = a["object_pose"].reshape(b, -1, 7)
    fix = a["fixture_pose"].reshape(b, -1, 7)[..., :3]
    obj = np.concatenate([obj[..., :3], _canon(obj[..., 3:])], axis=-1)
    parts = [a["eef_pos"].reshape(b, 3), _canon(a["eef_quat"].reshape(b, 4)),
             a["gripper_opening_m"].reshape(b, 1), a["gripper_command"].reshape(b, 1), obj.reshape(b, -1),
             fix.reshape(b, -1), a["fixture_joint_pos"].reshape(b, -1),
             (obj[..., :3] - eef).reshape(b, -1), (fix - eef).reshape(b, -1)]
    parts += [a[k].reshape(b, -1) for k in keys[len(FEATURE_KEYS):]]   # joint_pos, then the optional
    return np.concatenate(parts, axis=1).astype(np.float32)


def switch_feature(step, instruction_step, n_steps: int) -> np.ndarray:
    """(B, 1) float32: 1 where the current instruction took effect at a step > 0 (a switch, not the
    episode's first instruction) fewer than n_steps steps ago, else 0. Steps are sim control steps."""
    step = np.asarray(step, np.int64).reshape(-1)
    since = step - np.asarray(instruction_step, np.int64).reshape(-1)
    on = (np.asarray(instruction_step).reshape(-1) > 0) & (since >= 0) & (since < n_steps)
    return on.astype(np.float32)[:, None]


def model_features(obs: dict, cfg: ModelConfig) -> np.ndarray:
    """The input features of a model with configuration cfg: features() (no optional columns when
    the switch feature follows them), then switch_feature() of obs["step"], obs["instruction_step"]
    if cfg.switch_steps > 0 (ValueError when they are missing)."""
    f = features(obs, optional=not cfg.switch_steps, joint_pos=cfg.joint_pos)
    if not cfg.switch_steps:
        return f
    if "step" not in obs or "instruction_step" not in obs:
        raise ValueError("observation lacks step / instruction_step (this policy sees how long ago the "
                         "instruction changed)")
    sw = switch_feature(obs["step"], obs["instruction_step"], cfg.switch_steps)
    if len(sw) != len(f):
        raise ValueError(f"step: batch size {len(sw)}, eef_pos has {len(f)}")
    return np.concatenate([f, sw], axis=1)


def obs_batch(msgs) -> dict:
    """The features() dict of a list of observation_t messages (the live policy process)."""
    return {"eef_pos": [m.eef_pos for m in msgs], "eef_quat": [m.eef_quat for m in msgs],
            "gripper_opening_m": [m.gripper_opening_m for m in msgs],
            "gripper_command": [m.gripper_command for m in msgs],
            "object_pose": [m.object_pose for m in msgs],
            "fixture_pose": [m.fixture_pose for m in msgs],
            "fixture_joint_pos": [m.fixture_joint_pos for m in msgs],
            "joint_pos": [m.joint_pos for m in msgs], "joint_vel": [m.joint_vel for m in msgs],
            "step": [m.step for m in msgs], "instruction_step": [m.instruction_step for m in msgs]}


def words(text: str) -> list[str]:
    return text.lower().split()


def build_vocab(instructions: list[str]) -> list[str]:
    """Sorted words of the training instructions; id 0 is padding, word i has id i + 1."""
    return sorted({w for s in instructions for w in words(s)})


# ---------------------------------------------------------------------------- model
def _mlp(sizes: list[int]) -> nn.Sequential:
    mods: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        mods.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            mods.append(nn.SiLU())
    return nn.Sequential(*mods)


class FlowPolicy(nn.Module):
    def __init__(self, cfg: ModelConfig, vocab: list[str], instructions: list[str],
                 obs_mean, obs_std, info: dict | None = None, act_mean=None, act_std=None):
        super().__init__()
        self.cfg, self.vocab, self.instructions = cfg, list(vocab), list(instructions)
        self.info = dict(info or {})            # training config, dataset hashes, ... (JSON)
        self.word_id = {w: i + 1 for i, w in enumerate(self.vocab)}
        self.obs_mean = torch.as_tensor(np.asarray(obs_mean, np.float32)).reshape(cfg.obs_dim)
        self.obs_std = torch.as_tensor(np.maximum(np.asarray(obs_std, np.float32), STD_FLOOR))
        # per-dimension action normalisation: the flow runs on (action - act_mean) / act_std so the
        # unit noise has the same scale relative to every action dimension (rotation deltas are
        # ~0.04, the gripper +-1); sample() maps back. Defaults (0, 1) = no normalisation.
        ad = cfg.action_dim
        self.act_mean = torch.as_tensor(np.zeros(ad, np.float32) if act_mean is None else
                                        np.asarray(act_mean, np.float32)).reshape(ad)
        self.act_std = torch.as_tensor(np.ones(ad, np.float32) if act_std is None else
                                       np.maximum(np.asarray(act_std, np.float32), ACT_STD_FLOOR)
                                       ).reshape(ad)
        h, a = cfg.hidden, cfg.horizon * cfg.action_dim
        self.words = nn.Embedding(len(self.vocab) + 1, cfg.word_dim, padding_idx=0)
        self.lang = _mlp([cfg.word_dim, cfg.lang_hidden, 2 * cfg.layers * h])
        self.obs_enc = _mlp([cfg.obs_dim, cfg.obs_hidden, cfg.obs_hidden])
        self.in_x = nn.Linear(a, h)
        self.in_obs = nn.Linear(cfg.obs_hidden, h, bias=False)
        self.in_t = nn.Linear(cfg.time_dim, h, bias=False)
        self.hidden = nn.ModuleList(nn.Linear(h, h) for _ in range(cfg.layers - 1))
        self.out = nn.Linear(h, a)
        freqs = torch.exp(torch.linspace(0, math.log(1000.0), cfg.time_dim // 2))
        self.register_buffer("freqs", freqs, persistent=False)

    # ---- language
    def tokenize(self, texts: list[str]) -> np.ndarray:
        """(B, L) int64 word ids (0 = padding); UnknownInstruction for an unseen word."""
        ids = []
        for s in texts:
            ws = words(s)
            if not ws:
                raise UnknownInstruction(f"empty instruction; known: {self._known()}")
            for w in ws:
                if w not in self.word_id:
                    raise UnknownInstruction(f"unknown word {w!r} in instruction {s!r}; "
                                             f"known instructions: {self._known()}")
            ids.append([self.word_id[w] for w in ws])
        out = np.zeros((len(ids), max(map(len, ids), default=1)), np.int64)
        for i, r in enumerate(ids):
            out[i, :len(r)] = r
        return out

    def _known(self) -> str:
        return "; ".join(repr(s) for s in self.instructions)

    def film(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, layers, 2, hidden) FiLM (gamma, beta) of token-id rows."""
        mask = (tokens > 0).float().unsqueeze(-1)
        pooled = (self.words(tokens) * mask).sum(1) / mask.sum(1).clamp(min=1.0)
        return self.lang(pooled).view(-1, self.cfg.layers, 2, self.cfg.hidden)

    # ---- observation
    def normalize(self, feats) -> torch.Tensor:
        f = torch.as_tensor(np.asarray(feats, np.float32))
        if f.ndim == 2 and f.shape[1] > self.cfg.obs_dim:   # optional trailing features not used
            f = f[:, :self.cfg.obs_dim]
        if f.ndim != 2 or f.shape[1] != self.cfg.obs_dim:
            raise ValueError(f"features of shape {tuple(f.shape)}, expected (B, {self.cfg.obs_dim})")
        if not torch.isfinite(f).all():
            bad = int((~torch.isfinite(f)).any(1).nonzero()[0, 0])
            raise ValueError(f"non-finite observation features (row {bad})")
        return ((f - self.obs_mean) / self.obs_std).clamp(-CLIP, CLIP)

    def context(self, obs_n: torch.Tensor, tokens: torch.Tensor):
        """Per-state terms shared by all samples and Euler steps."""
        return self.in_obs(self.obs_enc(obs_n)), self.film(tokens)

    def temb(self, t: torch.Tensor) -> torch.Tensor:
        ang = t.unsqueeze(-1) * self.freqs
        return self.in_t(torch.cat([ang.sin(), ang.cos()], -1))

    def velocity(self, x: torch.Tensor, t_term: torch.Tensor, ctx) -> torch.Tensor:
        """x (B, n, H*A) at time embedding term t_term (broadcastable to (B, n, hidden))."""
        c_obs, film = ctx
        h = torch.nn.functional.silu(self.in_x(x) + c_obs.unsqueeze(1) + t_term)
        for i in range(self.cfg.layers):
            h = torch.addcmul(film[:, i, 1].unsqueeze(1), h, 1.0 + film[:, i, 0].unsqueeze(1))
            if i < self.cfg.layers - 1:
                h = torch.nn.functional.silu(self.hidden[i](h))
        return self.out(h)

    def normalize_actions(self, chunks: torch.Tensor) -> torch.Tensor:
        """(B, H*A) raw action chunks -> the flow's normalised space."""
        b = chunks.shape[0]
        return ((chunks.view(b, self.cfg.horizon, self.cfg.action_dim) - self.act_mean)
                / self.act_std).reshape(b, -1)

    def loss(self, obs_n, tokens, x1, x0, t) -> torch.Tensor:
        """Flow-matching MSE for normalised chunks x1 (B, H*A) (normalize_actions), noise x0 and
        times t (B,)."""
        xt = (1 - t[:, None]) * x0 + t[:, None] * x1
        v = self.velocity(xt.unsqueeze(1), self.temb(t).unsqueeze(1),
                          self.context(obs_n, tokens)).squeeze(1)
        return torch.mean((v - (x1 - x0)) ** 2)

    @torch.inference_mode()
    def sample(self, obs_features, instruction_ids, n: int = 1, seed: int = 0,
               generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> np.ndarray:
        """(B, n, horizon, action_dim) float32 chunks in [-1, 1].

        obs_features: (B, D) from features(); instruction_ids: (B, L) word ids from tokenize()
        (or a list of B instruction strings). Deterministic for a given seed (or generator);
        `noise` (B, n, horizon*dim) replaces the drawn initial noise."""
        if isinstance(instruction_ids, (list, tuple)) and instruction_ids and \
                isinstance(instruction_ids[0], str):
            instruction_ids = self.tokenize(list(instruction_ids))
        obs_n = self.normalize(obs_features)
        tok = torch.as_tensor(np.asarray(instruction_ids, np.int64))
        b = obs_n.shape[0]
        if tok.ndim != 2 or tok.shape[0] != b:
            raise ValueError(f"instruction ids of shape {tuple(tok.shape)} for {b} states")
        if tok.min() < 0 or tok.max() > len(self.vocab):
            raise ValueError("instruction ids outside the vocabulary")
        g = generator or torch.Generator().manual_seed(int(seed))
        cfg = self.cfg
        shape = (b, n, cfg.horizon * cfg.action_dim)
        if noise is not None:  # caller-drawn noise: e.g. one seed per row, independent of batching
            if tuple(noise.shape) != shape:
                raise ValueError(f"noise of shape {tuple(noise.shape)}, expected {shape}")
            x = noise.to(torch.float32).clone()
        else:
            x = torch.randn(*shape, generator=g)
        ctx = self.context(obs_n, tok)
        k = cfg.flow_steps
        dt = 1.0 / k
        t_terms = self.temb(torch.arange(k, dtype=torch.float32) * dt)
        for i in range(k):
            x = x.add_(self.velocity(x, t_terms[i], ctx), alpha=dt)
        x = x.view(b, n, cfg.horizon, cfg.action_dim) * self.act_std + self.act_mean
        return x.clamp_(-1.0, 1.0).numpy().copy()

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())
    # ---- checkpoint
    def config_json(self) -> dict:
        return {"format": FORMAT, "format_version": FORMAT_VERSION, "model": asdict(self.cfg),
                "vocab": self.vocab, "instructions": self.instructions,
                "norm": {"obs_mean": self.obs_mean.tolist(),
                         "obs_std": self.obs_std.tolist(), "std_floor": STD_FLOOR, "clip": CLIP,
                         "act_mean": self.act_mean.tolist(), "act_std": self.act_std.tolist()},
                "params": self.num_params(), "info": self.info}

    def save(self, path: str) -> None:
        """Write config.json + weights.npz into `path` atomically (temp dir + rename)."""
        save_dir(path, {WEIGHTS: self.weights_npz()}, self.config_json())

    def weights_npz(self) -> bytes:
        buf = io.BytesIO()
        np.savez(buf, **{k: v.detach().cpu().numpy().astype(np.float32)
                         for k, v in self.state_dict().items()})
        return buf.getvalue()


def save_dir(path: str, files: dict[str, bytes], config: dict) -> None:
    """Directory `path` with `files` and config.json (recording each file's sha256), replaced
    atomically: written to a temp dir, then swapped in by renames (old copy removed)."""
    path = os.path.abspath(path)
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    config = dict(config, files={k: hashlib.sha256(v).hexdigest() for k, v in files.items()})
    tmp = tempfile.mkdtemp(dir=parent, prefix=".tmp-" + os.path.basename(path) + "-")
    try:
        files = dict(files, **{CONFIG: json.dumps(config, indent=1, sort_keys=True,
                                                  allow_nan=False).encode() + b"\n"})
        for name, data in files.items():
            with open(os.path.join(tmp, name), "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        old = None
        if os.path.exists(path):
            old = tempfile.mkdtemp(dir=parent, prefix=".old-" + os.path.basename(path) + "-")
            os.replace(path, os.path.join(old, "d"))
        os.replace(tmp, path)
        if old:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def read_dir(path: str, fmt: str, version: int) -> tuple[dict, dict]:
    """(config, {file: np arrays}) of a directory written by save_dir; CheckpointError if bad."""
    cpath = os.path.join(path, CONFIG)
    try:
        with open(cpath, "rb") as f:
            config = json.loads(f.read())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no {CONFIG} (not a checkpoint directory)") from None
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{cpath}: unreadable or corrupt: {e}") from None
    if not isinstance(config, dict) or config.get("format") != fmt:
        raise CheckpointError(f"{cpath}: not a {fmt} checkpoint "
                              f"(format {config.get('format') if isinstance(config, dict) else None!r})")
    if config.get("format_version") != version:
        raise CheckpointError(f"{cpath}: {fmt} version {config.get('format_version')!r}, "
                              f"this code reads version {version}")
    arrays = {}
    for name, digest in config.get("files", {}).items():
        fpath = os.path.join(path, name)
        try:
            with open(fpath, "rb") as f:
                data = f.read()
        except OSError as e:
            raise CheckpointError(f"{fpath}: missing or unreadable: {e}") from None
        if hashlib.sha256(data).hexdigest() != digest:
            raise CheckpointError(f"{fpath}: sha256 mismatch (corrupt or partially written)")
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                arrays[name] = {k: z[k] for k in z.files}
        except Exception as e:  # zipfile/format errors of many kinds
            raise CheckpointError(f"{fpath}: not a valid npz: {e}") from None
    return config, arrays


def load(path: str) -> FlowPolicy:
    """The policy saved in checkpoint directory `path` (CheckpointError if it is not valid)."""
    config, arrays = read_dir(path, FORMAT, FORMAT_VERSION)
    try:
        cfg = ModelConfig(**config["model"])
        pol = FlowPolicy(cfg, config["vocab"], config["instructions"],
                         config["norm"]["obs_mean"], config["norm"]["obs_std"], config.get("info"),
                         config["norm"].get("act_mean"), config["norm"].get("act_std"))
        w = arrays[WEIGHTS]
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: bad {CONFIG}: {e!r}") from None
    sd = pol.state_dict()
    if set(w) != set(sd):
        raise CheckpointError(f"{path}: weights {sorted(set(w) ^ set(sd))} missing or unexpected")
    for k, v in w.items():
        if v.shape != tuple(sd[k].shape) or v.dtype != np.float32:
            raise CheckpointError(f"{path}: weight {k} is {v.dtype}{v.shape}, "
                                  f"expected float32{tuple(sd[k].shape)}")
    pol.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in w.items()})
    pol.eval()
    return pol
