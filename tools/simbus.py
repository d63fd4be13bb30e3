"""Shared LCM plumbing: channel names, safe decoding, and a small sim client.

    from simbus import Bus, SimClient
    bus = Bus("udpm://239.255.76.67:7667?ttl=0")
    sim = SimClient(bus, sim_id)          # or SimClient.discover(bus)
    obs = sim.reset(env=0, seed=3, instruction="put the bowl on the plate")
    while not obs.episode_over:
        obs = sim.act(obs, [[0, 0, 0, 0, 0, 0, -1]] * 5)

Everything is single-threaded: messages are handled inside the waiting calls.
No single message takes a process down: every subscription (Bus.subscribe, Bus.subscribe_raw, or
bus.lc.subscribe) runs under one guard that counts undecodable messages (decode(): BadMessage) and
failing handlers instead of raising; see Bus for what still propagates on purpose.
"""
from __future__ import annotations

import itertools
import select
import struct
import sys
import time
from dataclasses import dataclass, field

import lcm
import numpy as np

from cli import UserError

from resteer import (action_chunk_t, event_t, image_t, instruction2_t, instruction_t, observation_t,
                     physics_state_t, policy_info_t, sim_command_t, sim_info_t)

# channel -> type (docs/messages.md); logs store no types, this table is the contract
OBS = "RESTEER_OBS"
ACTION = "RESTEER_ACTION"
INSTRUCTION = "RESTEER_INSTRUCTION"
INSTRUCTION2 = "RESTEER_INSTRUCTION2"   # instruction2_t: a switch that drops or finishes the queued actions
SIM_CMD = "RESTEER_SIM_CMD"
SIM_INFO = "RESTEER_SIM_INFO"
EVENT = "RESTEER_EVENT"
SAMPLE_REQUEST = "RESTEER_SAMPLE_REQUEST"
SAMPLE_REPLY = "RESTEER_SAMPLE_REPLY"
IMAGE_PREFIX = "RESTEER_IMAGE_"
POLICY_INFO = "RESTEER_POLICY_INFO"
CHANNEL_TYPES = {OBS: observation_t, ACTION: action_chunk_t, INSTRUCTION: instruction_t, INSTRUCTION2: instruction2_t,
                 SIM_CMD: sim_command_t, SIM_INFO: sim_info_t, EVENT: event_t, POLICY_INFO: policy_info_t}


def channel_type(channel: str):
    """The LCM type carried by a channel, or None if it is not one of ours."""
    if channel.startswith(IMAGE_PREFIX):
        return image_t
    if channel.startswith("RESTEER_SIGNED_"):   # --auth-key: any robot-path channel, wrapped (tools/auth.py)
        from resteer import signed_message_t
        return signed_message_t
    if channel in (SAMPLE_REQUEST, SAMPLE_REPLY):
        from resteer import action_sample_reply_t, action_sample_request_t
        return action_sample_request_t if channel == SAMPLE_REQUEST else action_sample_reply_t
    return CHANNEL_TYPES.get(channel)


def now_us() -> int:
    return int(time.time() * 1e6)


class BadMessage(ValueError):
    """A message that cannot be decoded as its type: wrong type, truncated, absurd array lengths."""


def decode(lcm_type, data: bytes):
    """data decoded as lcm_type, or BadMessage for anything wrong with it (struct.error, ValueError,
    UnicodeDecodeError, IndexError, OverflowError, MemoryError, ..., also inside nested types such as
    the physics_state_t of an observation_t). The one decode path for bus and log messages."""
    try:
        return lcm_type.decode(data)
    except Exception as e:
        kind = "struct.error" if isinstance(e, struct.error) else type(e).__name__
        raise BadMessage(f"cannot decode {len(data)} bytes as {lcm_type.__name__}: {kind}: {e}") from None


WARN_FIRST, WARN_EVERY = 5, 1000   # warnings per channel and kind: the first 5, then every 1000th


class Bus:
    """An LCM handle on which no single message takes the process down.

    The one safe path: `bus.lc` is a guarded LCM handle, so every callback subscribed on it runs
    under one guard, whether through
      subscribe(channel, lcm_type, handler)  handler(channel, msg), msg decoded with decode()
      subscribe_raw(channel, handler)        handler(channel, bytes), for handlers that peek first
                                             (peek_observation) and decode with simbus.decode()
    or bus.lc.subscribe(channel, callback) directly (e.g. a Bus subclass adding authentication).
    A message that cannot be decoded (BadMessage from decode() / peek_observation(), or a
    struct.error / UnicodeDecodeError out of a raw handler) is dropped and counted in
    decode_errors; any other Exception a handler raises is counted in handler_errors and the
    message is dropped. Each prints one `warning:` line on stderr, rate-limited per channel and
    kind (the first WARN_FIRST, then every WARN_EVERY-th with the count so far), and calls
    on_warning(channel, line) if set (e.g. to publish an ERROR event). Handling goes on with the
    next message.
    Propagating out of handle() on purpose, to stop the tool: BaseExceptions that are not
    Exceptions (KeyboardInterrupt, SystemExit, GeneratorExit) and the classes in Bus.FATAL
    (cli.UserError: a tool's deliberate fatal condition, e.g. the evaluator giving up on a rollout
    after --max-attempts). A handler that means to stop its tool raises one of these.
    """
    FATAL = (UserError,)

    def __init__(self, url: str = ""):
        self.lc = _GuardedLCM(lcm.LCM(url) if url else lcm.LCM(), self)
        self.decode_errors = 0
        self.handler_errors = 0
        self.on_warning = None        # called as on_warning(channel, line) for each warning printed
        self._warned: dict = {}       # (channel, kind) -> count

    def _warn(self, channel: str, kind: str, text: str) -> None:
        n = self._warned[(channel, kind)] = self._warned.get((channel, kind), 0) + 1
        if n > WARN_FIRST and n % WARN_EVERY:
            return
        more = (f" ({n} so far)" if n > WARN_FIRST else
                f" (further ones on {channel}: every {WARN_EVERY}th)" if n == WARN_FIRST else "")
        line = f"warning: {channel}: {text}{more}"
        print(line, file=sys.stderr, flush=True)
        if self.on_warning is not None:
            try:
                self.on_warning(channel, line)
            except self.FATAL:
                raise
            except Exception as e:  # a failing hook must not turn a warning into a crash
                print(f"warning: on_warning hook failed: {type(e).__name__}: {e}", file=sys.stderr)

    def _guarded(self, callback):
        """callback(channel, data) surviving anything but deliberate stops (class docstring)."""
        def call(ch, data):
            try:
                callback(ch, data)
            except self.FATAL:
                raise
            except (BadMessage, struct.error, UnicodeDecodeError) as e:
                self.decode_errors += 1
                self._warn(ch, "decode", str(e) if isinstance(e, BadMessage) else
                           f"cannot decode {len(data)} bytes: {type(e).__name__}: {e}")
            except Exception as e:
                self.handler_errors += 1
                name = getattr(callback, "__qualname__", None) or type(callback).__name__
                self._warn(ch, "handler", f"{name} failed on a {len(data)}-byte message: "
                           f"{type(e).__name__}: {e}")
        call.__qualname__ = getattr(callback, "__qualname__", "handler")
        return call

    def subscribe(self, channel: str, lcm_type, handler, queue_capacity: int = 10000):
        """handler(channel, msg) with msg decoded as lcm_type; guarded (class docstring)."""
        def typed(ch, data):
            handler(ch, decode(lcm_type, data))
        typed.__qualname__ = getattr(handler, "__qualname__", "handler")
        sub = self.lc.subscribe(channel, typed)
        sub.set_queue_capacity(queue_capacity)
        return sub

    def subscribe_raw(self, channel: str, handler, queue_capacity: int = 10000):
        """handler(channel, data: bytes); it decodes with decode() / peek_observation(); guarded."""
        sub = self.lc.subscribe(channel, handler)
        sub.set_queue_capacity(queue_capacity)
        return sub

    def error_counts(self) -> str:
        """'D undecodable messages, H handler errors' for a tool's summary line."""
        return f"{self.decode_errors} undecodable messages, {self.handler_errors} handler errors"

    def publish(self, channel: str, msg) -> None:
        self.lc.publish(channel, msg.encode())

    def handle(self, timeout_s: float) -> bool:
        """Handle at most one message, waiting up to timeout_s. True if one was handled."""
        r, _, _ = select.select([self.lc.fileno()], [], [], max(timeout_s, 0.0))
        if r:
            self.lc.handle()
            return True
        return False


class _GuardedLCM:
    """An lcm.LCM whose subscribe() puts every callback under its Bus's guard; the rest passes through."""

    def __init__(self, lc, bus: Bus):
        self._lc, self._bus = lc, bus

    def subscribe(self, channel: str, callback):
        return self._lc.subscribe(channel, self._bus._guarded(callback))

    def __getattr__(self, name):
        return getattr(self._lc, name)


def obs_dict(o) -> dict:
    """The observation fields a scripted driver needs, as numpy (world frame)."""
    return {
        "eef_pos": np.array(o.eef_pos), "eef_quat": np.array(o.eef_quat),
        "joint_pos": np.array(o.joint_pos), "gripper_opening_m": o.gripper_opening_m,
        "objects": {n: np.array(p) for n, p in zip(o.object_names, o.object_pose)},
        "fixtures": {n: np.array(p[:3]) for n, p in zip(o.fixture_names, o.fixture_pose)},
        "joints": dict(zip(o.fixture_joint_names, o.fixture_joint_pos)),
        "step": o.step, "instruction": o.instruction,
    }


def state_of(o) -> physics_state_t:
    """The physics state carried by an observation (for set-state)."""
    return o.state


class SimError(RuntimeError):
    pass


@dataclass
class SimClient:
    """Drives the envs of one sim daemon through the bus (lock-step)."""
    bus: Bus
    sim_id: str
    timeout_s: float = 10.0
    obs: dict = field(default_factory=dict)          # env -> latest observation
    events: list = field(default_factory=list)       # every event of this sim, in order
    info: object = None
    _ids: itertools.count = field(default_factory=lambda: itertools.count(1))

    def __post_init__(self):
        self.bus.subscribe(OBS, observation_t, self._on_obs)
        self.bus.subscribe(EVENT, event_t, self._on_event)
        self.bus.subscribe(SIM_INFO, sim_info_t, self._on_info)

    @staticmethod
    def discover(bus: Bus, timeout_s: float = 10.0) -> "SimClient":
        found = []
        sub = bus.subscribe(SIM_INFO, sim_info_t, lambda ch, m: found.append(m))
        t_end = time.time() + timeout_s
        while not found and time.time() < t_end:
            bus.handle(0.1)
        bus.lc.unsubscribe(sub)
        if not found:
            raise SimError(f"no sim daemon on the bus within {timeout_s} s")
        client = SimClient(bus, found[0].sim_id)
        client.info = found[0]
        return client

    def _on_obs(self, ch, o):
        if o.sim_id == self.sim_id:
            self.obs[o.env_id] = o

    def _on_event(self, ch, e):
        if e.sim_id == self.sim_id:
            self.events.append(e)

    def _on_info(self, ch, i):
        if i.sim_id == self.sim_id:
            self.info = i

    def wait(self, pred, what: str, timeout_s: float | None = None):
        t_end = time.time() + (timeout_s or self.timeout_s)
        while True:
            r = pred()
            if r:
                return r
            if time.time() > t_end:
                raise SimError(f"timed out waiting for {what}")
            self.bus.handle(0.05)

    def wait_info(self):
        return self.wait(lambda: self.info, "sim info")

    def command(self, command: int, env: int = 0, **fields) -> int:
        c = sim_command_t()
        c.utime = now_us()
        c.sim_id = self.sim_id
        c.env_id = env
        c.request_id = next(self._ids) + 1000 * env
        c.command = command
        c.episode_id = fields.pop("episode_id", c.request_id)
        c.state = fields.pop("state", physics_state_t())
        for k, v in fields.items():
            setattr(c, k, v)
        self.bus.publish(SIM_CMD, c)
        return c.request_id

    def _answer(self, req: int, types) -> event_t:
        def find():
            for e in self.events:
                if e.request_id == req and e.type in types + (event_t.REJECTED_INPUT,):
                    return e
        e = self.wait(find, f"answer to request {req}")
        if e.type == event_t.REJECTED_INPUT:
            raise SimError(e.message)
        return e

    def _first_obs(self, env: int, episode: int, step: int):
        return self.wait(lambda: (o := self.obs.get(env)) is not None and o.episode_id == episode
                         and o.step == step and o, f"observation of env {env} step {step}")

    def reset(self, env: int, seed: int, instruction: str, step_limit: int = 300,
              warmup_steps: int = 10, stop_on_success: str = "", episode_id: int | None = None):
        """Start an episode from a random layout; returns the step-0 observation."""
        episode = episode_id if episode_id is not None else seed
        req = self.command(sim_command_t.RESET, env, episode_id=episode, layout_seed=seed,
                           instruction=instruction, step_limit=step_limit,
                           warmup_steps=warmup_steps, stop_on_success=stop_on_success)
        self._answer(req, (event_t.EPISODE_START,))
        return self._first_obs(env, episode, 0)

    def set_state(self, env: int, state, step: int, instruction: str, step_limit: int = 300,
                  stop_on_success: str = "", episode_id: int = 0):
        """Start an episode from a saved physics state; returns its first observation."""
        req = self.command(sim_command_t.SET_STATE, env, episode_id=episode_id, state=state,
                           step=step, instruction=instruction, step_limit=step_limit,
                           stop_on_success=stop_on_success)
        self._answer(req, (event_t.STATE_SET,))
        return self._first_obs(env, episode_id, step)

    def send_chunk(self, o, actions, n_execute: int | None = None) -> None:
        a = action_chunk_t()
        a.utime = now_us()
        a.sim_id, a.env_id, a.episode_id, a.obs_step = o.sim_id, o.env_id, o.episode_id, o.step
        a.instruction = o.instruction
        # the sim's action space (sim info): EEF_DELTA 7 values per action, JOINT_VELOCITY 8
        a.action_space = self.info.action_space if self.info is not None else action_chunk_t.EEF_DELTA
        dim = 8 if a.action_space == action_chunk_t.JOINT_VELOCITY else 7
        acts = np.asarray(actions, dtype=np.float32).reshape(-1, dim)
        a.horizon, a.dim = acts.shape
        a.actions = acts.tolist()
        a.n_execute = n_execute or a.horizon
        self.bus.publish(ACTION, a)

    def act(self, o, actions, n_execute: int | None = None):
        """Send a chunk answering o and wait until the env has executed it (queue empty again)."""
        self.send_chunk(o, actions, n_execute)
        env, ep = o.env_id, o.episode_id
        return self.wait(lambda: (n := self.obs.get(env)) is not None and n.episode_id == ep
                         and n.step > o.step and (n.queued_actions == 0 or n.episode_over) and n,
                         f"env {env} to execute the chunk for step {o.step}")

    def instruct(self, text: str, env: int = -1, apply_at_step: int = -1, episode_id: int = -1,
                 source: int = instruction_t.OPERATOR) -> None:
        m = instruction_t()
        m.utime = now_us()
        m.sim_id, m.env_id, m.episode_id = self.sim_id, env, episode_id
        m.text, m.apply_at_step, m.source = text, apply_at_step, source
        self.bus.publish(INSTRUCTION, m)

    def shutdown(self) -> None:
        self.command(sim_command_t.SHUTDOWN, -1)


_OBS_FP = observation_t._get_packed_fingerprint()


def answers(mode: str, o) -> bool:
    """Whether a responder in --answer `mode` answers observation o: all; initial = under the reset's
    instruction (instruction_step 0); switched = after a switch. o=None only checks the mode."""
    if mode not in ("all", "initial", "switched"):
        raise UserError(f"--answer {mode!r}: want all, initial or switched")
    return o is None or mode == "all" or (o.instruction_step == 0) == (mode == "initial")


def peek_observation(data: bytes):
    """(sim_id, env_id, episode_id, step, episode_over, instruction, queued_actions) of an encoded
    observation_t without decoding the rest (~30x faster): lets a policy skip the observations
    that need no answer. Relies on the field order of observation_t, which is never edited.
    Raises BadMessage (a ValueError) for anything that is not an observation_t."""
    import struct
    if data[:8] != _OBS_FP:
        raise BadMessage("not an observation_t (fingerprint mismatch)")
    pos = 16  # fingerprint, utime

    def string():
        nonlocal pos
        (n,) = struct.unpack_from(">i", data, pos)
        if not 1 <= n <= len(data) - pos - 4:   # LCM strings count their NUL
            raise struct.error(f"string length {n} at byte {pos}")
        s = data[pos + 4: pos + 4 + n - 1].decode("utf-8", "replace")   # as observation_t.decode
        pos += 4 + n
        return s
    try:
        sim_id = string()
        env_id, episode_id = struct.unpack_from(">iq", data, pos)
        pos += 12
        string()  # scene
        pos += 8  # layout_seed
        step, _, over = struct.unpack_from(">iib", data, pos)
        pos += 9
        instruction = string()
        pos += 8  # task_index, instruction_step
        (queued,) = struct.unpack_from(">i", data, pos)
    except (struct.error, UnicodeDecodeError) as e:
        raise BadMessage(f"truncated observation_t: {e}") from None
    return sim_id, env_id, episode_id, step, bool(over), instruction, queued
