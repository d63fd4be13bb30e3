"""Policy process: observations in, action chunks out; action samples for the CMI scorer.

    build/resteer-sim --envs 8 --threads 2 &
    .venv/bin/python tools/serve_policy.py --checkpoint ckpt/base &
    .venv/bin/python tools/serve_policy.py --backend openpi --host gpu-box --port 8000 &
    .venv/bin/python tools/serve_policy.py --policy policy/examples/toy_policy.py:ToyPolicy &   # your own

Reactive and stateless about instructions: whenever an observation says an env has
no queued actions (episode start, after --n-execute actions, right after a switch),
it infers a chunk under the observation's instruction. Observations that arrive
together are batched across envs. The noise of each chunk is seeded from (--seed,
layout seed, step, instruction), so rollouts do not depend on batching or timing.
It also answers action_sample_request_t (N chunks per instruction at one state).
Bad input (NaN observations, unknown instructions, malformed requests) gets one
stderr line and an ERROR event, and the process keeps serving everyone else; so do
undecodable messages (truncated, wrong type, a damaged nested physics_state_t) and a
handler that fails on a message (simbus.Bus: counted, warnings rate-limited per channel).
The exit line (--run-s, SIGTERM, ^C) gives the counts.
It announces itself on RESTEER_POLICY_INFO (policy_info_t, at start and 1 Hz): backend, checkpoint,
sha256 of its weights (cli.weights_sha256), noise scale, n_execute, seed, answer mode and code commit,
so an evaluation records which policy answered and refuses to mix two (docs/evaluation.md "Provenance").
A backend that needs cameras (openpi, docs/openpi.md) gets the frames of the
observation's own episode and step (RESTEER_IMAGE_<CAMERA>): an observation waits
up to --camera-timeout-s for them. An unreachable or dropped openpi server keeps
the observations pending (one error line per outage) and is retried with backoff.
--policy module:Class (or path/to/file.py:Class; backend "python", tools/policy_api.py,
docs/own_policy.md) serves a Python policy object in-process: infer(obs) -> {"actions": (H, D)} with
obs the openpi map's keys (the same dict an openpi server would get), sample(obs, n, seed) for CMI.
Its replies are checked as openpi's are; a failing or malformed one is that observation's error.
--auth-key FILE (tools/auth.py, docs/deploy.md "Threat model and authentication"): chunks and
events are signed (RESTEER_SIGNED_<X>), and only signed, fresh, non-replayed observations and
camera frames are served; plain, replayed or badly signed ones are refused and counted.
--lift-steps N (end-effector-delta policies): the first N steps after a switch are a fixed lift (gripper
open, straight up 2.5 cm per step, LIFT_ACTION), then the policy answers as usual; it needs no state or
task knowledge (without it the policy often stays on the old task's object: docs/results/switch_lift.md).
The announcement's checkpoint then ends in {"lift_steps":N}, so evaluations record it.
--switched-checkpoint DIR (local backend): from a switch on (an observation whose instruction_step > 0),
this checkpoint answers instead of --checkpoint; plain rollouts never see it. Serve the base before any
switch and a refined policy after: plain-task skill is the base's by construction. Stateless like the rest:
the observation says whether its episode has switched. The announcement ends in
{"switched_checkpoint":DIR,"switched_sha256":...}, so evaluations and the results index record both.
A checkpoint trained with a switch input (tools/train_bc.py --switch-steps) gets it from each observation's
step and instruction_step (policy/model.py model_features): nothing to configure here.
"""
from __future__ import annotations

import json
import signal
import sys
import threading
import time
import zlib
from dataclasses import asdict, dataclass, replace

import numpy as np

import cli
from cli import UserError
from openpi_backend import ACTION_SPACES, BadReply, ImageCache, Unavailable, build_request, check_reply, load_map
from auth import open_bus
from simbus import (ACTION, EVENT, IMAGE_PREFIX, OBS, POLICY_INFO, SAMPLE_REPLY, SAMPLE_REQUEST, Bus, answers,
                    decode, now_us, peek_observation)

from resteer import (action_chunk_t, action_sample_reply_t, action_sample_request_t, event_t,
                     image_t, observation_t, policy_info_t)


@dataclass
class Args:
    checkpoint: str = "ckpt/base"  # local policy checkpoint directory
    backend: str = "local"         # local | openpi | python (= --policy)
    policy: str = ""               # your Python policy: module:Class or path/to/file.py:Class (backend python; docs/own_policy.md)
    policy_kwargs: str = ""        # --policy: the class's keyword arguments as a JSON object ("" = none)
    host: str = "localhost"        # openpi policy server host
    port: int = 8000               # openpi policy server port
    openpi_map: str = ""           # openpi keys <- our fields: libero ("" = default), droid, or a JSON file (docs/openpi.md)
    openpi_timeout_s: float = 30.0  # openpi: wait this long for a reply before reconnecting
    camera_timeout_s: float = 1.0  # wait this long for an observation's camera frames
    lcm_url: str = ""              # LCM provider ("" = LCM default)
    sim_id: str = ""               # serve only this sim ("" = every sim on the bus)
    n_execute: int = 0             # actions of each chunk the sim executes before asking again (0 = the backend's: 5; openpi: the map's, droid 8)
    seed: int = 0                  # sampling seed
    policy_id: str = "policy"      # our id in events and sample replies
    threads: int = 1               # torch threads
    noise_scale: float = 0.5       # scale of the flow's initial noise for rollout chunks (< 1 = closer to the mode; 0.5 measured best, docs/performance.md); sample replies (CMI) always use 1
    run_s: float = 0.0             # exit after this many seconds (0 = until killed)
    answer: str = "all"            # all | initial (only under the reset's instruction) | switched (only after a switch): share envs with another responder, e.g. tools/expert.py --answer switched
    gather_ms: float = 0.0         # wait up to this long after an observation for others to batch with (lock-step evaluation: more rows per call, less CPU; 0 = answer at once, for real time)
    lift_steps: int = 0            # after a switch, first this many steps of LIFT_ACTION, then the policy (end-effector-delta policies; 0 = off)
    switched_checkpoint: str = ""  # local backend: this checkpoint answers from a switch on (instruction_step > 0); "" = --checkpoint throughout
    auth_key: str = ""             # shared key file (chmod 600): sign chunks and events, serve only signed observations and frames ("" = no authentication; docs/deploy.md)

    def check(self) -> None:
        cli.choice("--backend", self.backend, ("local", "openpi", "python"))
        if self.policy or self.backend == "python":
            import policy_api
            if self.backend == "openpi":
                raise UserError("--policy serves a Python policy (backend python): drop --backend openpi")
            if not self.policy:
                raise UserError("--backend python needs --policy module:Class (or path/to/file.py:Class)")
            policy_api.parse_spec(self.policy)
            policy_api.parse_kwargs(self.policy_kwargs)
            load_map(self.openpi_map)
        elif self.backend == "local":
            cli.checkpoint("--checkpoint", self.checkpoint)
        else:
            cli.in_range("--port", self.port, 1, 65535)
            load_map(self.openpi_map)
        if self.switched_checkpoint:
            if self.backend != "local" or self.policy:
                raise UserError("--switched-checkpoint goes with a local --checkpoint (backend local)")
            cli.checkpoint("--switched-checkpoint", self.switched_checkpoint)
        cli.positive("--openpi-timeout-s", self.openpi_timeout_s)
        cli.nonneg("--camera-timeout-s", self.camera_timeout_s)
        cli.nonneg("--n-execute", self.n_execute)
        cli.in_range("--threads", self.threads, 1, 256)
        cli.nonneg("--noise-scale", self.noise_scale)
        cli.nonneg("--run-s", self.run_s)
        cli.nonneg("--gather-ms", self.gather_ms)
        cli.in_range("--lift-steps", self.lift_steps, 0, LIFT_STEPS_MAX)
        answers(self.answer, None)


BATCH_ROWS = 8  # inference batch shape, fixed
LIFT_ACTION = (0.0, 0.0, 0.5, 0.0, 0.0, 0.0, -1.0)  # --lift-steps: +z 0.5 x 0.05 m = 2.5 cm per step, no rotation, gripper open
LIFT_STEPS_MAX = 40   # 1 m of lift: more is never useful
INFO_PERIOD_S = 1.0  # policy_info_t heartbeat period


def policy_info(args: Args) -> policy_info_t:
    """Our announcement (RESTEER_POLICY_INFO), once the backend is up (args.n_execute resolved)."""
    m = policy_info_t()
    m.utime, m.policy_id, m.backend = now_us(), args.policy_id, args.backend
    if args.backend == "local":
        m.checkpoint = cli.checkpoint("--checkpoint", args.checkpoint)   # a run directory means its policy/
        m.weights_sha256 = cli.weights_sha256(args.checkpoint)
    elif args.backend == "python":   # the spec (+ its keyword arguments) and its module's source
        import policy_api
        kw = policy_api.parse_kwargs(args.policy_kwargs)
        m.checkpoint = args.policy + (" " + json.dumps(kw, sort_keys=True, separators=(",", ":")) if kw else "")
        m.weights_sha256 = policy_api.source_sha256(args.policy)
    else:
        m.checkpoint, m.weights_sha256 = f"openpi://{args.host}:{args.port}", ""
    serving = {}   # part of what answers: recorded by evaluations, and not the same policy as without
    if args.lift_steps:
        serving["lift_steps"] = args.lift_steps
    if args.switched_checkpoint:
        serving["switched_checkpoint"] = cli.checkpoint("--switched-checkpoint", args.switched_checkpoint)
        serving["switched_sha256"] = cli.weights_sha256(args.switched_checkpoint)
    if serving:
        m.checkpoint += " " + json.dumps(serving, separators=(",", ":"))
    m.noise_scale, m.n_execute, m.seed = float(args.noise_scale), int(args.n_execute), int(args.seed)
    m.answer, m.code_commit = args.answer, cli.code_commit()
    return m


def row_seed(seed: int, o) -> int:
    """Seed of one observation's chunk: independent of batching, env and sim."""
    base = o.layout_seed if o.layout_seed >= 0 else o.episode_id
    return zlib.crc32(f"{seed}|{base}|{o.step}|{o.instruction}".encode()) & 0x7FFFFFFF


class LocalBackend:
    def __init__(self, checkpoint: str, threads: int, noise_scale: float = 1.0):
        self.noise_scale = noise_scale
        import torch
        from policy import model as pm
        torch.set_num_threads(cli.positive("--threads", threads))
        self.model = cli.load_policy(checkpoint)   # a run directory means its policy/
        self.model.eval()
        self.pm, self.torch = pm, torch
        cfg = self.model.cfg
        self.shape = (cfg.horizon, cfg.action_dim)
        # 8 values per action: DROID joint velocities + gripper position (a droid_kitchen policy)
        self.action_space = action_chunk_t.JOINT_VELOCITY if cfg.action_dim == 8 else action_chunk_t.EEF_DELTA

    def features(self, obs: list) -> np.ndarray:
        """The model's input features of observation messages (raises ValueError)."""
        return self.pm.model_features(self.pm.obs_batch(obs), self.model.cfg)

    def chunks(self, obs: list, seeds: list[int]) -> np.ndarray:
        """(B, horizon, dim) for observations (raises ValueError/UnknownInstruction)."""
        feats = self.features(obs)
        tokens = self.model.tokenize([o.instruction for o in obs])
        h, a = self.shape
        noise = self.torch.stack([self.torch.randn(1, h * a, generator=self.torch.Generator().manual_seed(s))
                                  for s in seeds]) * self.noise_scale
        # always the same batch shape (padded groups of BATCH_ROWS): a row's result then does not
        # depend on how many other envs happened to ask at the same time (GEMM kernels vary by shape)
        out = []
        for i in range(0, len(obs), BATCH_ROWS):
            f, t, z = feats[i:i + BATCH_ROWS], tokens[i:i + BATCH_ROWS], noise[i:i + BATCH_ROWS]
            pad = BATCH_ROWS - len(f)
            if pad:
                f = np.concatenate([f, np.repeat(f[:1], pad, 0)])
                t = np.concatenate([t, np.repeat(t[:1], pad, 0)])
                z = self.torch.cat([z, z[:1].repeat(pad, 1, 1)])
            out.append(self.model.sample(f, t, n=1, noise=z)[:BATCH_ROWS - pad, 0])
        return np.concatenate(out)

    def samples(self, o, instructions: list[str], n: int, seed: int) -> np.ndarray:
        """(L, n, horizon, dim): n chunks per instruction at observation o, one batched call."""
        feats = np.repeat(self.features([o]), len(instructions), axis=0)
        tokens = self.model.tokenize(instructions)
        return self.model.sample(feats, tokens, n=n, seed=seed)


class OptionalImages(ImageCache):
    """--policy's camera frames: waited for only from sims that publish them (seen one); the observations
    of a sim that sends none within --camera-timeout-s are served without the image keys."""
    optional = True

    def __init__(self, cameras):
        super().__init__(cameras)
        self.senders, self.without = set(), set()   # sim ids that sent frames / that publish none

    def add(self, ch, img) -> None:
        super().add(ch, img)
        if img.sim_id not in self.senders:
            if len(self.senders) >= MAX_REPORTED:   # bounded under a flood of forged ids
                self.senders.clear()
            self.senders.add(img.sim_id)
            self.without.discard(img.sim_id)


class PolicyFailed(ValueError):
    what = "policy"   # the policy raised: reported once per env and episode, as a malformed reply is


class PythonBackend:
    """--policy module:Class (tools/policy_api.py): a Python policy object in-process, one infer(obs)
    per observation with the openpi map's request dict (openpi_backend.build_request); its reply is
    checked as an openpi server's (check_reply: (H, dim), finite, in [-1, 1] within 1e-3, clipped)."""
    batched = False

    def __init__(self, args):
        import policy_api
        self.api, self.spec = policy_api, args.policy
        self.map = load_map(getattr(args, "openpi_map", ""))
        out = self.map["outputs"]
        self.dim, self.action_space, self.n_execute = out["dim"], ACTION_SPACES[out["action_space"]], out["n_execute"]
        self.cameras = sorted({s["camera"] for s in self.map["inputs"].values() if "camera" in s})
        self.images = OptionalImages(self.cameras)
        self.no_images = dict(self.map, inputs={k: s for k, s in self.map["inputs"].items() if "camera" not in s})
        self.prompt_keys = [k for k, s in self.map["inputs"].items() if "text" in s]
        self.policy = policy_api.load_policy_class(args.policy, policy_api.parse_kwargs(getattr(args, "policy_kwargs", "")))
        self.episodes: set = set()   # (sim, env, episode) already inferred for: reset() once per new episode

    def request(self, o, prompt: str | None = None) -> dict:
        frames = self.images.get(o, stale_ok=True) if self.cameras else {}
        if frames is None:
            if o.sim_id in self.images.senders:
                raise ValueError(f"no camera frames ({', '.join(self.cameras)}) for episode {o.episode_id} "
                                 f"step {o.step}")
            return build_request(self.no_images, o, {}, prompt)   # this sim publishes no cameras
        return build_request(self.map, o, frames, prompt)

    def call(self, name: str, *a):
        try:
            return getattr(self.policy, name)(*a)
        except Exception as e:
            raise PolicyFailed(f"policy {self.spec}: {name}() raised {self.api._last(e)}") from None

    def chunks(self, obs: list, seeds: list[int]) -> np.ndarray:
        """(B, horizon, dim), one infer per observation; seeds are unused (infer takes none)."""
        out = []
        for o in obs:
            req = self.request(o)
            key = (o.sim_id, o.env_id, o.episode_id)
            if key not in self.episodes:
                if len(self.episodes) >= MAX_REPORTED:
                    self.episodes.clear()
                self.episodes.add(key)
                if callable(getattr(self.policy, "reset", None)):
                    self.call("reset")
            out.append(self.check(self.call("infer", req)))
        return np.stack(out)

    def check(self, reply) -> np.ndarray:
        if isinstance(reply, dict) and "actions" in reply:
            try:
                dtype = np.asarray(reply["actions"]).dtype
            except Exception:   # ragged lists, objects numpy cannot take
                dtype = np.dtype(object)
            if dtype.kind not in "fiu":
                raise BadReply(f"policy {self.spec}: infer() returned actions of dtype {dtype}, want numbers")
        try:
            return check_reply(reply, self.dim)
        except BadReply as e:
            raise BadReply(f"policy {self.spec}: infer() returned {e}") from None

    def samples(self, o, instructions: list[str], n: int, seed: int) -> np.ndarray:
        """(L, n, horizon, dim): sample(obs, n, seed) per instruction ("prompt" = it), the same seed for each."""
        if not callable(getattr(self.policy, "sample", None)):
            raise ValueError(f"policy {self.spec} has no sample(obs, n, seed) method: sample requests (CMI) need it")
        base = self.request(o)
        out = []
        for text in instructions:
            a = self.call("sample", dict(base, **{k: text for k in self.prompt_keys}), int(n), int(seed))
            try:
                out.append(self.api.check_samples(a, n, self.dim))
            except ValueError as e:
                raise BadReply(f"policy {self.spec}: {e}") from None
        if len({a.shape for a in out}) != 1:
            raise BadReply(f"policy {self.spec}: sample() returned different horizons within one request")
        return np.stack(out)


MAX_REPORTED = 10_000   # (sim, env, episode, what) keys remembered for "said once per episode"
ERRORS_SAID = 100       # the first errors each get a line (and an ERROR event); then every 1000th


class Server:
    def __init__(self, args: Args, bus: Bus, backend, switched=None):
        self.args, self.bus, self.backend = args, bus, backend
        self.switched = switched or backend   # --switched-checkpoint: answers episodes that have switched
        self.pending: dict = {}       # (sim, env, episode) -> (latest observation needing a chunk, arrival time)
        self.requests: list = []      # (sample request, arrival time), answered once its frames are here
        self.reported: set = set()    # (sim, env, episode, what): errors said once per episode
        self.down = None              # kind of the backend outage already reported (None: serving)
        self.images = backend.images if getattr(backend, "cameras", ()) else None
        self.n_chunks = self.n_samples = self.n_errors = 0

    def error(self, o, what: str, msg: str) -> None:
        key = (o.sim_id, o.env_id, o.episode_id, what) if o is not None else None
        if key in self.reported:
            return
        if key:
            if len(self.reported) >= MAX_REPORTED:   # bounded under a flood of forged ids
                self.reported.clear()
            self.reported.add(key)
        self.n_errors += 1
        if self.n_errors > ERRORS_SAID and self.n_errors % 1000:   # a flood: every 1000th is said
            return
        print(f"{self.args.policy_id}: error: {msg}" + (f" ({self.n_errors} errors so far)" if self.n_errors > ERRORS_SAID
                                                         else ""), file=sys.stderr)
        e = event_t()
        e.utime, e.sim_id, e.type, e.message = now_us(), self.args.policy_id, event_t.ERROR, msg
        e.env_id = o.env_id if o is not None else -1
        e.episode_id = o.episode_id if o is not None else -1
        e.step = o.step if o is not None else -1
        e.request_id, e.end_reason, e.instruction, e.success, e.success_step, e.n_tasks = -1, 0, "", False, -1, 0
        self.bus.publish(EVENT, e)

    def outage(self, e: Unavailable) -> None:
        """Report a backend outage once per kind (until the backend serves again)."""
        if e.kind != self.down:
            self.down = e.kind
            self.error(None, "server", str(e))

    def on_obs_raw(self, ch, data: bytes) -> None:
        """Peek at the header first: most observations (queued actions left) need no full decode.
        Undecodable ones (BadMessage, also a damaged nested physics_state_t) are counted and
        reported by the bus (Bus.subscribe_raw; on_bus_warning publishes the ERROR event)."""
        sim_id, env_id, episode, step, over, _, queued = peek_observation(data)
        if self.args.sim_id and sim_id != self.args.sim_id:
            return
        if queued or over:   # the env moved on: nothing to answer
            self.moved_on(sim_id, env_id, episode, step)
            return
        self.on_obs(ch, decode(observation_t, data))

    def on_bus_warning(self, ch, line: str) -> None:
        """An undecodable message or a failed handler (rate-limited by the bus): an ERROR event too."""
        e = event_t()
        e.utime, e.sim_id, e.type, e.message = now_us(), self.args.policy_id, event_t.ERROR, line
        e.env_id, e.episode_id, e.step, e.request_id = -1, -1, -1, -1
        e.end_reason, e.instruction, e.success, e.success_step, e.n_tasks = 0, "", False, -1, 0
        self.bus.publish(EVENT, e)

    def on_obs(self, ch, o) -> None:
        if self.args.sim_id and o.sim_id != self.args.sim_id:
            return
        if o.queued_actions or o.episode_over or not answers(self.args.answer, o):   # nothing for us to answer
            self.moved_on(o.sim_id, o.env_id, o.episode_id, o.step)
            return
        key = (o.sim_id, o.env_id, o.episode_id)   # a newer observation replaces a waiting one, keeping its wait time
        self.pending[key] = (o, self.pending[key][1] if key in self.pending else time.monotonic())

    def moved_on(self, sim_id: str, env_id: int, episode: int, step: int) -> None:
        """Forget the waiting observation of this episode if this one is from its step or later. Keyed
        by episode, so an observation with another episode id (a forged one, or a copy of an old
        one) never cancels the answer to the real one."""
        p = self.pending.get((sim_id, env_id, episode))
        if p is not None and p[0].step <= step:
            del self.pending[(sim_id, env_id, episode)]

    def on_image(self, ch, img) -> None:
        if not self.args.sim_id or img.sim_id == self.args.sim_id:
            self.images.add(ch, img)

    def frames_ready(self, o, t0: float, now: float):
        """True: o's camera frames are here (or not needed); False: wait; None: timed out, none usable."""
        if self.images is None or self.images.get(o):
            return True
        optional = getattr(self.images, "optional", False)   # --policy: images only from sims that send them
        if optional and o.sim_id in self.images.without:
            return True
        if now - t0 < self.args.camera_timeout_s:
            return False
        if optional and o.sim_id not in self.images.senders:
            if len(self.images.without) >= MAX_REPORTED:
                self.images.without.clear()
            self.images.without.add(o.sim_id)
            print(f"{self.args.policy_id}: sim {o.sim_id} sent no {'+'.join(self.images.cameras)} frames within "
                  f"{self.args.camera_timeout_s} s: its observations go to the policy without image keys",
                  file=sys.stderr)
            return True
        stale = self.images.get(o, stale_ok=True) is not None
        self.error(o, "camera", f"env {o.sim_id}/{o.env_id} episode {o.episode_id} step {o.step}: no "
                   f"{'+'.join(self.images.cameras)} frame of that step within {self.args.camera_timeout_s} s; "
                   + ("using the newest earlier frames" if stale else "skipped (check the sim's --cameras)"))
        return True if stale else None

    def backend_of(self, o):
        """The backend that answers observation o: --switched-checkpoint's once its episode has switched."""
        return self.switched if o.instruction_step > 0 else self.backend

    def infer(self, obs: list) -> list:
        """(observation, chunk) for those served, one batch per backend; bad rows are reported, an
        outage keeps the rest pending."""
        if self.switched is not self.backend:
            groups = [[o for o in obs if self.backend_of(o) is b] for b in (self.backend, self.switched)]
            return [x for g, b in zip(groups, (self.backend, self.switched)) if g for x in self.infer_with(b, g)]
        return self.infer_with(self.backend, obs)

    def infer_with(self, backend, obs: list) -> list:
        seeds = [row_seed(self.args.seed, o) for o in obs]
        if getattr(backend, "batched", True):
            try:
                return list(zip(obs, backend.chunks(obs, seeds)))
            except Exception:  # a bad row (ValueError, or whatever a hostile observation causes): find it, serve the rest
                pass
        good = []
        for i, o in enumerate(obs):
            try:
                good.append((o, backend.chunks([o], [seeds[i]])[0]))
                self.down = None
            except ValueError as e:
                self.error(o, getattr(e, "what", "obs"), f"env {o.sim_id}/{o.env_id} step {o.step}: {e}")
            except Unavailable as e:
                self.outage(e)
                for p in obs[i:]:
                    self.pending.setdefault((p.sim_id, p.env_id, p.episode_id), (p, time.monotonic()))
                break
            except Exception as e:   # not a ValueError, but still this row's problem: report it, serve the rest
                self.error(o, "obs", f"env {o.sim_id}/{o.env_id} step {o.step}: {type(e).__name__}: {e}")
        return good

    def flush(self) -> None:
        """Infer for every env waiting for a chunk (one batch if the backend batches); answer requests."""
        now = time.monotonic()
        obs = []
        for key, (o, t0) in list(self.pending.items()):
            ready = self.frames_ready(o, t0, now)
            if ready is not False:
                del self.pending[key]
                if ready:
                    obs.append(o)
        n_lift, ask, lift = self.args.lift_steps, [], []
        for o in obs:   # --lift-steps: the observation at a switch gets the lift, not the policy
            (lift if n_lift and 0 < o.instruction_step == o.step else ask).append(o)
        for o, chunk in (self.infer(ask) if ask else []) + [(o, None) for o in lift]:
            is_lift = chunk is None
            if is_lift:
                chunk = np.tile(np.array(LIFT_ACTION), (n_lift, 1))
            c = action_chunk_t()
            c.utime = now_us()
            c.sim_id, c.env_id, c.episode_id, c.obs_step = o.sim_id, o.env_id, o.episode_id, o.step
            c.instruction = o.instruction
            c.action_space = getattr(self.backend, "action_space", action_chunk_t.EEF_DELTA)
            c.horizon, c.dim = chunk.shape
            c.actions = chunk.tolist()
            c.n_execute = c.horizon if is_lift else min(self.args.n_execute, c.horizon)
            self.bus.publish(ACTION, c)
            self.n_chunks += 1
        for item in list(self.requests):
            if self.frames_ready(item[0].observation, item[1], now) is not False:
                self.requests.remove(item)
                self.answer(item[0])

    def on_sample_request(self, ch, r) -> None:
        self.requests.append((r, time.monotonic()))

    def answer(self, r) -> None:
        rep = action_sample_reply_t()
        rep.utime, rep.responder, rep.request_id = now_us(), self.args.policy_id, r.request_id
        rep.action_space = getattr(self.backend, "action_space", action_chunk_t.EEF_DELTA)
        rep.error = ""
        rep.n_instructions, rep.instructions, rep.n_samples = r.n_instructions, list(r.instructions), r.n_samples
        rep.horizon, rep.dim, rep.n_values, rep.actions = 0, 0, 0, []
        try:
            if not 1 <= r.n_samples <= 4096 or not 1 <= r.n_instructions <= 256:
                raise ValueError(f"n_samples {r.n_samples} / n_instructions {r.n_instructions} out of range")
            a = self.backend_of(r.observation).samples(r.observation, list(r.instructions), r.n_samples, r.seed)
            rep.horizon, rep.dim = a.shape[2], a.shape[3]
            rep.actions = a.astype(np.float32).ravel().tolist()
            rep.n_values = len(rep.actions)
            self.n_samples += 1
            self.down = None
        except ValueError as e:
            rep.error = str(e)
            self.error(None, "sample", f"sample request {r.request_id} from {r.requester}: {e}")
        except Unavailable as e:
            rep.error = str(e)
            self.outage(e)
        except Exception as e:   # a malformed request the checks above missed: answer with the error
            rep.error = f"{type(e).__name__}: {e}"
            rep.horizon, rep.dim, rep.n_values, rep.actions = 0, 0, 0, []
            self.error(None, "sample", f"sample request {r.request_id} from {r.requester}: {rep.error}")
        self.bus.publish(SAMPLE_REPLY, rep)


def main(args: Args) -> int:
    answers(args.answer, None)
    if args.policy and args.backend in ("local", "python"):   # --policy alone means backend python
        args = replace(args, backend="python")
    elif args.backend == "python" or args.policy:
        raise UserError("--policy module:Class goes with --backend python (or no --backend)")
    bus = open_bus(args.lcm_url, args.auth_key, args.policy_id)   # a bad key file fails before the model loads
    if args.backend == "local":
        backend = LocalBackend(args.checkpoint, args.threads, args.noise_scale)
    elif args.backend == "openpi":
        from openpi_backend import OpenpiBackend
        backend = OpenpiBackend(args)
    elif args.backend == "python":
        backend = PythonBackend(args)
    else:
        raise UserError(f"unknown backend '{args.backend}' (local, openpi, python)")
    if args.n_execute < 0:
        raise UserError(f"--n-execute must be >= 0 (0 = the backend's), got {args.n_execute}")
    args = replace(args, n_execute=args.n_execute or getattr(backend, "n_execute", 5))
    if args.lift_steps and getattr(backend, "action_space", action_chunk_t.EEF_DELTA) != action_chunk_t.EEF_DELTA:
        raise UserError("--lift-steps needs an end-effector-delta policy (this one sends joint velocities)")
    switched = None
    if args.switched_checkpoint:
        if args.backend != "local":
            raise UserError("--switched-checkpoint goes with a local --checkpoint (backend local)")
        switched = LocalBackend(args.switched_checkpoint, args.threads, args.noise_scale)
        if switched.action_space != backend.action_space:
            raise UserError(f"--switched-checkpoint {args.switched_checkpoint} sends another action space than "
                            f"--checkpoint {args.checkpoint}")
    srv = Server(args, bus, backend, switched)
    info = policy_info(args)
    bus.on_warning = srv.on_bus_warning   # undecodable messages, failed handlers: an ERROR event each (rate-limited)
    bus.subscribe_raw(OBS, srv.on_obs_raw, 10000)   # with --auth-key: verified, then the inner bytes
    bus.subscribe(SAMPLE_REQUEST, action_sample_request_t, srv.on_sample_request, queue_capacity=100)
    for cam in getattr(backend, "cameras", ()):
        bus.subscribe(IMAGE_PREFIX + cam.upper(), image_t, srv.on_image, queue_capacity=1000)
    print(f"{args.policy_id}: serving {args.backend} policy ({asdict(args)}; {info.checkpoint}"
          + (f", weights sha256 {info.weights_sha256}" if info.weights_sha256 else "") + f", code {info.code_commit or '-'})"
          + (f"; signed messages only (key id {bus.verifier.key_id})" if args.auth_key else ""), file=sys.stderr)
    t_end = time.time() + args.run_s if args.run_s > 0 else float("inf")
    stop: list = []   # SIGTERM ends the loop like --run-s, so the summary line is printed
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    t_info = 0.0
    try:
        while time.time() < t_end and not stop:
            if time.monotonic() - t_info >= INFO_PERIOD_S:   # at start, then 1 Hz
                t_info = time.monotonic()
                info.utime = now_us()
                bus.publish(POLICY_INFO, info)
            if bus.handle(0.05):
                while bus.handle(0.0):  # drain what arrived together, then infer one batch
                    pass
            if srv.pending and args.gather_ms > 0:   # let more envs join this batch (results do not change)
                deadline = min(t0 for _, t0 in srv.pending.values()) + args.gather_ms / 1000
                while len(srv.pending) < BATCH_ROWS and (left := deadline - time.monotonic()) > 0:
                    bus.handle(left)
            srv.flush()
    finally:   # also on ^C: what was served, and what was survived
        print(f"{args.policy_id}: {srv.n_chunks} chunks, {srv.n_samples} sample replies, "
              f"{srv.n_errors} errors, {bus.error_counts()}"
              + (f"; auth: {bus.verifier.summary()}" if args.auth_key else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
