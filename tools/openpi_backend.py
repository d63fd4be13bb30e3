r"""openpi backend of tools/serve_policy.py: forwards observations to an openpi policy server.

    .venv/bin/python tools/serve_policy.py --backend openpi --host gpu-box --port 8000 \
        [--openpi-map droid] &                      # built-in maps: libero (default), droid; or a JSON file

The stock openpi protocol (websocket, msgpack with numpy arrays via openpi_client.msgpack_numpy):
the server sends a metadata dict when a client connects; each request is one observation dict
(with a "prompt"); the reply holds "actions" (horizon x dim), or a str traceback after which the
server closes the connection. There is no batch and no noise input: N chunks = N requests.

The map (--openpi-map: libero = LIBERO_MAP (default), droid = DROID_MAP below, or a JSON file; docs/openpi.md) says how a request dict is
built from an observation_t and its camera frames, and what the reply must look like. The
connection is lazy, reconnects after a drop and backs off while the server is unreachable; those
problems raise Unavailable (serve_policy keeps the observation pending and reports each outage
once), malformed replies raise BadReply (a ValueError: reported per env and episode).
"""
from __future__ import annotations

import inspect
import io
import json
import math
import sys
import time

import numpy as np

from cli import UserError

# LIBERO (pi05_libero, pi0_libero, ...): the observation keys of openpi's examples/libero/main.py.
# Flip: that example rotates robosuite renders (OpenGL, bottom row first) by 180 degrees; our
# frames are top row first (image_t), so the same training-time orientation is a horizontal flip.
LIBERO_MAP = {
    "inputs": {
        "observation/image": {"camera": "agentview", "size": 224, "flip": "horizontal"},
        "observation/wrist_image": {"camera": "wrist", "size": 224, "flip": "horizontal"},
        "observation/state": {"state": ["eef_pos", "eef_axis_angle", "gripper_qpos"], "dtype": "float32"},
        "prompt": {"text": "instruction"},
    },
    "outputs": {"action_space": "eef_delta", "dim": 7, "n_execute": 5},   # replan_steps 5 of that example
}
# DROID (pi05_droid, pi0_fast_droid, ...): the keys of openpi's examples/droid/main.py; 15 x 8 chunks
# (joint velocities + gripper position) of which the example executes 8 (open-loop horizon).
# Cameras: the droid_kitchen sim's exterior_1_left and wrist; tools/robot_bridge.py publishes a real
# robot's cameras under the same names (--cameras exterior_1_left=SERIAL,wrist=SERIAL).
DROID_MAP = {
    "inputs": {
        "observation/exterior_image_1_left": {"camera": "exterior_1_left", "size": 224},
        "observation/wrist_image_left": {"camera": "wrist", "size": 224},
        "observation/joint_position": {"state": ["joint_position"]},
        "observation/gripper_position": {"state": ["gripper_position"]},
        "prompt": {"text": "instruction"},
    },
    "outputs": {"action_space": "joint_velocity", "dim": 8, "n_execute": 8},
}
BUILTIN_MAPS = {"libero": LIBERO_MAP, "droid": DROID_MAP}
MAX_OPENING_M = 0.08   # the fingers' full opening (2 x 0.04 m slide range, sim/scenes/libero_goal.xml)


def _axis_angle(wxyz) -> np.ndarray:
    """robosuite's quat2axisangle (as LIBERO's state uses it), for our wxyz quaternions."""
    w = min(max(float(wxyz[0]), -1.0), 1.0)
    den = math.sqrt(1.0 - w * w)
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return np.asarray(wxyz[1:4], dtype=np.float64) * 2.0 * math.acos(w) / den


# state sources: name -> observation_t -> values (world frame; docs/openpi.md)
STATE = {
    "eef_pos": lambda o: np.asarray(o.eef_pos, np.float64),                        # 3, m
    "eef_quat": lambda o: np.asarray(o.eef_quat, np.float64),                      # 4, wxyz
    "eef_axis_angle": lambda o: _axis_angle(o.eef_quat),                           # 3, rad
    "gripper_qpos": lambda o: np.array([o.gripper_opening_m / 2, -o.gripper_opening_m / 2]),  # 2, m
    "gripper_opening": lambda o: np.array([o.gripper_opening_m]),                  # 1, m
    "gripper_position": lambda o: np.array([min(max(1 - o.gripper_opening_m / MAX_OPENING_M, 0), 1)]),  # 0 open..1 closed
    "gripper_command": lambda o: np.array([o.gripper_command]),                    # 1, -1 open..+1 close
    "joint_position": lambda o: np.asarray(o.joint_pos, np.float64),               # 7, rad
    "joint_velocity": lambda o: np.asarray(o.joint_vel, np.float64),               # 7, rad/s
    "last_action": lambda o: np.asarray(o.last_action, np.float64),                # 7
}
FLIPS = {"none": lambda a: a, "horizontal": lambda a: a[:, ::-1], "vertical": lambda a: a[::-1],
         "rot180": lambda a: a[::-1, ::-1]}
ACTION_SPACES = {"eef_delta": 0, "joint_velocity": 1}   # action_chunk_t.EEF_DELTA / JOINT_VELOCITY


class Unavailable(RuntimeError):
    """The server cannot be asked now (kind: unreachable, disconnected, timeout)."""

    def __init__(self, kind: str, msg: str):
        super().__init__(msg)
        self.kind = kind


class BadReply(ValueError):
    what = "reply"


def load_map(path: str) -> dict:
    """The map in `path` ("" or "libero" = LIBERO_MAP, "droid" = DROID_MAP, else a JSON file over
    LIBERO_MAP's defaults), checked; a UserError says what is wrong."""
    m = json.loads(json.dumps(BUILTIN_MAPS.get(path or "libero", LIBERO_MAP)))
    if path and path not in BUILTIN_MAPS:
        try:
            with open(path) as f:
                user = json.load(f)
        except (OSError, ValueError) as e:
            raise UserError(f"cannot read openpi map {path}: {e}") from None
        if not isinstance(user, dict) or not set(user) <= {"inputs", "outputs"}:
            raise UserError(f"openpi map {path}: want an object with 'inputs' and/or 'outputs'")
        m["inputs"] = user.get("inputs", m["inputs"])
        m["outputs"].update(user.get("outputs", {}))
    where = f"openpi map {path or '(default LIBERO)'}"
    if not isinstance(m["inputs"], dict) or not m["inputs"]:
        raise UserError(f"{where}: 'inputs' must be a non-empty object")
    for key, spec in m["inputs"].items():
        kinds = {"camera", "state", "text", "value"} & set(spec if isinstance(spec, dict) else {})
        if len(kinds) != 1:
            raise UserError(f"{where}: input '{key}' needs exactly one of camera, state, text, value")
        if "camera" in spec:
            size = spec.setdefault("size", 224)
            spec["size"] = [size, size] if isinstance(size, int) else size
            if spec.setdefault("flip", "none") not in FLIPS or len(spec["size"]) != 2:
                raise UserError(f"{where}: input '{key}': flip one of {sorted(FLIPS)}, size N or [H, W]")
        if "state" in spec:
            bad = [s for s in spec["state"] if s not in STATE]
            if bad or spec.setdefault("dtype", "float32") not in ("float32", "float64"):
                raise UserError(f"{where}: input '{key}': unknown state {bad} (known: {sorted(STATE)}), "
                                "dtype float32|float64")
        if "text" in spec and spec["text"] != "instruction":
            raise UserError(f"{where}: input '{key}': text must be \"instruction\"")
    out = m["outputs"]
    if out.get("action_space") not in ACTION_SPACES or not isinstance(out.get("dim"), int):
        raise UserError(f"{where}: outputs need action_space ({', '.join(ACTION_SPACES)}) and an int dim")
    if not isinstance(out.get("n_execute"), int) or out["n_execute"] < 1:
        raise UserError(f"{where}: outputs.n_execute (actions executed per chunk) must be an int >= 1")
    return m


def decode_image(img) -> np.ndarray:
    """An image_t as uint8 HxWx3 (raises ValueError)."""
    if img.encoding == 0:   # RAW_RGB
        a = np.frombuffer(bytes(img.data), np.uint8)
        if a.size != img.width * img.height * 3:
            raise ValueError(f"camera {img.camera}: {a.size} raw bytes for {img.width}x{img.height}")
        return a.reshape(img.height, img.width, 3)
    if img.encoding == 1:   # JPEG
        from PIL import Image
        try:
            return np.asarray(Image.open(io.BytesIO(bytes(img.data))).convert("RGB"))
        except Exception as e:  # PIL raises several types for corrupt data
            raise ValueError(f"camera {img.camera}: cannot decode JPEG: {e}") from None
    raise ValueError(f"camera {img.camera}: unknown encoding {img.encoding}")


class ImageCache:
    """The latest frames of each (sim, env, camera), keyed by (episode, step)."""

    def __init__(self, cameras, depth: int = 8):
        self.cameras, self.depth, self.frames = tuple(cameras), depth, {}

    def add(self, ch, img) -> None:
        d = self.frames.setdefault((img.sim_id, img.env_id, img.camera), {})
        d[(img.episode_id, img.step)] = img
        while len(d) > self.depth:
            d.pop(next(iter(d)))

    def get(self, o, stale_ok: bool = False):
        """camera -> image_t of o's episode and step (or, stale_ok, its newest earlier step); None if missing."""
        got = {}
        for cam in self.cameras:
            d = self.frames.get((o.sim_id, o.env_id, cam), {})
            img = d.get((o.episode_id, o.step))
            if img is None and stale_ok:
                old = [i for (ep, st), i in d.items() if ep == o.episode_id and st < o.step]
                img = max(old, key=lambda i: i.step) if old else None
            if img is None:
                return None
            got[cam] = img
        return got


def build_request(m: dict, o, frames: dict, prompt: str | None = None) -> dict:
    """The openpi request for observation o with camera frames {camera: image_t} (raises ValueError)."""
    from openpi_client import image_tools
    req = {}
    for key, spec in m["inputs"].items():
        if "camera" in spec:
            if spec["camera"] not in frames:
                raise ValueError(f"no '{spec['camera']}' camera frame for step {o.step}")
            a = FLIPS[spec["flip"]](decode_image(frames[spec["camera"]]))
            h, w = spec["size"]
            req[key] = np.ascontiguousarray(image_tools.resize_with_pad(np.ascontiguousarray(a), h, w), np.uint8)
        elif "state" in spec:
            v = np.concatenate([STATE[s](o) for s in spec["state"]]).astype(spec["dtype"])
            if not np.isfinite(v).all():
                raise ValueError(f"non-finite state for '{key}'")
            req[key] = v
        elif "text" in spec:
            req[key] = prompt if prompt is not None else o.instruction
        else:
            req[key] = spec["value"]
    return req


def check_reply(reply, dim: int) -> np.ndarray:
    """reply["actions"] as float32 (H, dim) in [-1, 1] (within 1e-3, then clipped); raises BadReply."""
    if not isinstance(reply, dict) or "actions" not in reply:
        raise BadReply(f"reply without 'actions' ({type(reply).__name__} "
                       f"{sorted(map(str, reply))[:8] if isinstance(reply, dict) else ''})")
    try:
        a = np.asarray(reply["actions"], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise BadReply(f"actions are not numbers: {e}") from None
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] != dim:
        raise BadReply(f"actions of shape {a.shape}, want (horizon, {dim})")
    if not np.isfinite(a).all():
        raise BadReply("non-finite actions in the reply")
    if np.abs(a).max() > 1 + 1e-3:
        raise BadReply(f"actions outside [-1, 1] (max |a| = {np.abs(a).max():.4g})")
    return np.clip(a, -1, 1).astype(np.float32)


class Connection:
    """One websocket to the server: lazy connect, reconnect after a drop, back off while unreachable."""
    BACKOFF_S = (0.25, 2.0)   # first and longest wait between connection attempts

    def __init__(self, host: str, port: int, timeout_s: float, name: str = "policy"):
        self.uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}:{port}"
        self.timeout_s, self.name = timeout_s, name
        self.ws, self.metadata, self.next_try, self.delay, self.last = None, None, 0.0, self.BACKOFF_S[0], ""

    def check(self) -> None:
        """Raise Unavailable while backing off (cheap: call before building a request)."""
        if self.ws is None and time.monotonic() < self.next_try:
            raise Unavailable("unreachable", f"openpi server {self.uri} unreachable ({self.last}); retrying")

    def _connect(self) -> None:
        import websockets.sync.client
        from openpi_client import msgpack_numpy
        self.check()
        try:
            known = inspect.signature(websockets.sync.client.connect).parameters
            extra = {k: v for k, v in (("proxy", None), ("legacy", True)) if k in known}  # direct; websockets>=17
            ws = websockets.sync.client.connect(self.uri, compression=None, max_size=None,
                                                open_timeout=min(self.timeout_s, 10.0), **extra)
            try:
                self.metadata = msgpack_numpy.unpackb(ws.recv(timeout=self.timeout_s))
            except BaseException:
                ws.close()
                raise
        except Exception as e:  # refused, DNS, handshake, timeout, garbage metadata: all "unreachable"
            self.next_try, self.delay = time.monotonic() + self.delay, min(2 * self.delay, self.BACKOFF_S[1])
            self.last = f"{type(e).__name__}: {e}"
            raise Unavailable("unreachable", f"openpi server {self.uri} unreachable ({self.last}); "
                                             "retrying with backoff") from None
        self.ws, self.delay = ws, self.BACKOFF_S[0]
        print(f"{self.name}: connected to openpi server {self.uri} (metadata {str(self.metadata)[:300]})",
              file=sys.stderr)

    def close(self) -> None:
        if self.ws is not None:
            try:
                self.ws.close()
            except Exception:
                pass
        self.ws = None

    def infer(self, request: dict):
        """One request -> the unpacked reply (raises Unavailable, BadReply)."""
        import websockets
        from openpi_client import msgpack_numpy
        if self.ws is None:
            self._connect()
        try:
            self.ws.send(msgpack_numpy.packb(request))
            raw = self.ws.recv(timeout=self.timeout_s)
        except TimeoutError:
            self.close()
            raise Unavailable("timeout", f"openpi server {self.uri}: no reply within {self.timeout_s} s; "
                                         "reconnecting") from None
        except (OSError, websockets.exceptions.WebSocketException) as e:
            self.close()
            raise Unavailable("disconnected", f"openpi server {self.uri} disconnected "
                                              f"({type(e).__name__}: {e}); reconnecting") from None
        if isinstance(raw, str):   # openpi sends the traceback as text, then closes the connection
            self.close()
            tail = raw.strip().splitlines()[-1:] or [""]
            raise BadReply(f"server error: {tail[0][:300]}")
        try:
            return msgpack_numpy.unpackb(raw)
        except Exception as e:
            raise BadReply(f"undecodable reply ({len(raw)} bytes): {e}") from None


class OpenpiBackend:
    """serve_policy's backend interface: chunks(obs, seeds), samples(o, instructions, n, seed)."""
    batched = False   # one request per observation: serve_policy infers row by row

    def __init__(self, args):
        self.map = load_map(getattr(args, "openpi_map", ""))
        out = self.map["outputs"]
        self.dim, self.action_space = out["dim"], ACTION_SPACES[out["action_space"]]
        self.n_execute = out["n_execute"]     # serve_policy's default --n-execute (open-loop horizon)
        self.cameras = sorted({s["camera"] for s in self.map["inputs"].values() if "camera" in s})
        self.images = ImageCache(self.cameras)
        self.conn = Connection(getattr(args, "host", "localhost"), getattr(args, "port", 8000),
                               getattr(args, "openpi_timeout_s", 30.0), getattr(args, "policy_id", "policy"))
        self.n_requests = 0

    def request(self, o, prompt: str | None = None) -> dict:
        """The request dict for o (camera frames from the cache; raises ValueError)."""
        frames = self.images.get(o, stale_ok=True) if self.cameras else {}
        if frames is None:
            raise ValueError(f"no camera frames ({', '.join(self.cameras)}) for episode {o.episode_id} "
                             f"step {o.step} (is the sim started with --cameras?)")
        return build_request(self.map, o, frames, prompt)

    def infer(self, req: dict) -> np.ndarray:
        self.n_requests += 1
        return check_reply(self.conn.infer(req), self.dim)

    def chunks(self, obs: list, seeds: list[int]) -> np.ndarray:
        """(B, horizon, dim), one request per observation; seeds are unused (no noise input)."""
        self.conn.check()
        return np.stack([self.infer(self.request(o)) for o in obs])

    def samples(self, o, instructions: list[str], n: int, seed: int) -> np.ndarray:
        """(L, n, horizon, dim): n sequential requests per instruction (slow: L * n round trips)."""
        self.conn.check()
        base = self.request(o)
        prompt_keys = [k for k, s in self.map["inputs"].items() if "text" in s]
        out = []
        for text in instructions:
            req = dict(base, **{k: text for k in prompt_keys})
            out.append([self.infer(req) for _ in range(n)])
        if len({c.shape for row in out for c in row}) != 1:
            raise BadReply("replies of different horizons within one sample request")
        return np.asarray(out, dtype=np.float32)
