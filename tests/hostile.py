"""Hostile messages for the tests: populated samples of every LCM type, and byte-level mutations.

    from hostile import all_types, sample, mutations
    for cls in all_types():
        for bad in mutations(sample(cls, rng).encode(), rng):
            ...

Samples are built from the generated Python classes' own field tables (__slots__, __typenames__,
__dimensions__), so a new type in lcmtypes/ is covered without touching this file.
"""
from __future__ import annotations

import importlib
import random
import struct
from pathlib import Path

LCMTYPES = Path(__file__).resolve().parent.parent / "lcmtypes"
HUGE_LENGTHS = (0x7FFFFFFF, 0x10000000, 0x20000000, 0x40000000, -1, -0x80000000, 0, 1 << 24)
PRIMITIVES = {"int8_t": "b", "int16_t": "h", "int32_t": "i", "int64_t": "q", "float": "f",
              "double": "d", "boolean": "?", "byte": "B", "string": "s"}


def type_names() -> list[str]:
    """Every type defined in lcmtypes/*.lcm (one struct per file, named like the file)."""
    return sorted(p.stem for p in LCMTYPES.glob("*.lcm"))


def type_class(name: str):
    return getattr(importlib.import_module("resteer"), name)


def all_types() -> list:
    return [type_class(n) for n in type_names()]


def _value(typename: str, rng: random.Random, n: int):
    kind = PRIMITIVES.get(typename)
    if kind is None:
        return sample(type_class(typename.split(".")[-1]), rng, n)
    if kind == "s":
        return "".join(rng.choice("abcxyz _-") for _ in range(rng.randint(0, 12)))
    if kind == "?":
        return rng.random() < 0.5
    if kind in "fd":
        return rng.uniform(-2, 2)
    bits = {"b": 7, "B": 8, "h": 15, "i": 31, "q": 63}[kind]
    return rng.randrange(0, 1 << bits) if kind == "B" else rng.randint(-(1 << bits) // 64, (1 << bits) // 64)


def sample(cls, rng: random.Random, n: int = 3):
    """A message of type cls with every field filled: variable arrays get n elements, their count
    fields set to match; nested types are filled the same way."""
    msg = cls()
    counts = {d for dims in cls.__dimensions__ if dims for d in dims if isinstance(d, str)}
    for name, typename, dims in zip(cls.__slots__, cls.__typenames__, cls.__dimensions__):
        if name in counts:
            setattr(msg, name, n)
            continue
        if not dims:
            setattr(msg, name, _value(typename, rng, n))
            continue

        def build(level: int):
            size = n if isinstance(dims[level], str) else dims[level]
            if level == len(dims) - 1:
                return [_value(typename, rng, n) for _ in range(size)]
            return [build(level + 1) for _ in range(size)]
        v = build(0)
        if typename == "byte":
            v = bytes(v)
        setattr(msg, name, v)
    return msg


def length_offsets(data: bytes, max_len: int = 64) -> list[int]:
    """Offsets (after the fingerprint) of 4-byte big-endian values in 0..max_len: every array count
    and string length of a sample is among them."""
    return [i for i in range(8, len(data) - 3) if 0 <= struct.unpack_from(">i", data, i)[0] <= max_len]


def mutations(data: bytes, rng: random.Random, n_random: int = 20):
    """Hostile variants of one encoded message: huge/negative lengths at every length-like offset,
    every truncation, bit flips, garbage after a valid fingerprint, random bytes, oversized."""
    for i in length_offsets(data):
        for v in HUGE_LENGTHS:
            yield data[:i] + struct.pack(">i", v) + data[i + 4:]
    for cut in range(0, len(data), max(1, len(data) // 64)):
        yield data[:cut]
    for _ in range(n_random):
        b = bytearray(data)
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        yield bytes(b)
        yield data[:8] + rng.randbytes(rng.randint(0, 2 * len(data)))
        yield rng.randbytes(rng.randint(0, 64))
    yield data + rng.randbytes(1024)
    yield data[:8] + b"\xff" * 70000


def record(name: str, data: bytes) -> bytes:
    """One input record of build/decode-check."""
    return name.encode() + b"\0" + struct.pack(">I", len(data)) + data


# ---------------------------------------------------------------------------------------------
# A bus fuzzer: hostile traffic on every channel while real processes run (tests/test_hostile_bus.py)

def _foreign(msg, rng):
    """Give every sim_id field (nested too) an id no real sim has."""
    for name, typename in zip(msg.__slots__, msg.__typenames__):
        if name == "sim_id":
            setattr(msg, name, f"fuzz-{rng.randrange(1 << 30)}")
        elif typename.startswith("resteer."):
            v = getattr(msg, name)
            for m in (v if isinstance(v, list) else [v]):
                _foreign(m, rng)
    return msg


def byte_level(channels: list[str], real: list[bytes], rng: random.Random):
    """Endless (channel, bytes): mutations of foreign-id samples of every type (huge lengths in every
    field, nested included; truncations; bit flips; garbage after a valid fingerprint; random and
    oversized bytes), and truncations of the real messages seen on the bus. None of these can decode
    into a valid message for a real sim (a mutation that decodes keeps a foreign sim id)."""
    kinds = all_types()
    while True:
        cls = rng.choice(kinds)
        base = _foreign(sample(cls, rng, n=rng.randint(1, 4)), rng).encode()
        for bad in mutations(base, rng, n_random=4):
            yield rng.choice(channels), bad
        if real:
            r = rng.choice(real)
            yield rng.choice(channels), r[:rng.randrange(len(r))]


def well_formed(sim_id: str, n_envs: int, instructions: list[str], channels: list[str], rng: random.Random):
    """Endless (channel, bytes) of well-formed but hostile messages: NaN/inf in actions, states and
    observations; unknown sim/env/episode ids; unknown instructions; absurd counts; every type on
    every channel; forged heartbeats and events. None names a running episode of the real sim, so
    none may change what a real sim or policy does (an attacker who knows live ids needs the
    authenticated robot path)."""
    from resteer import (action_chunk_t, action_sample_request_t, event_t, instruction2_t, instruction_t,
                         observation_t, physics_state_t, sim_command_t, sim_info_t)
    from simbus import ACTION, EVENT, INSTRUCTION, INSTRUCTION2, OBS, SAMPLE_REQUEST, SIM_CMD, SIM_INFO
    nan, inf = float("nan"), float("inf")
    unknown_episode = lambda: rng.choice([rng.randrange(1 << 40, 1 << 62), -rng.randrange(2, 1 << 40)])  # noqa: E731
    env = lambda: rng.choice([rng.randrange(n_envs), 99, -7, (1 << 31) - 1])  # noqa: E731
    real_env = lambda: rng.randrange(n_envs)  # noqa: E731
    kinds = all_types()
    while True:
        k = rng.randrange(9)
        if k == 0:  # actions: NaN/inf/out of range, absurd counts, unknown env or episode
            a = sample(action_chunk_t, rng, n=rng.choice([1, 5, 10]))
            a.sim_id, a.env_id, a.episode_id = sim_id, env(), unknown_episode()
            a.dim = len(a.actions[0])
            a.actions = [[rng.choice([nan, inf, -inf, 3.0, 0.0]) for _ in row] for row in a.actions]
            a.n_execute = rng.choice([0, -1, 10 ** 6, a.horizon])
            yield ACTION, a.encode()
        elif k == 1:  # instructions: unknown text, unknown env/episode, absurd steps
            m = instruction_t()
            m.utime, m.sim_id, m.env_id = rng.randrange(1 << 62), rng.choice([sim_id, ""]), env()
            m.episode_id = unknown_episode()
            m.text = rng.choice(instructions + ["fly to the moon", "", "x" * 3000])
            m.apply_at_step, m.source = rng.choice([-5, 0, 10 ** 9, (1 << 31) - 1]), rng.randrange(-128, 128)
            yield INSTRUCTION, m.encode()
            m2 = instruction2_t()   # the same as instruction_t, with any queue mode (0, 1, or invalid)
            for f in m.__slots__:
                setattr(m2, f, getattr(m, f))
            m2.queue_at_switch = rng.choice([0, 1, 2, -1, 127, -128])
            yield INSTRUCTION2, m2.encode()
        elif k == 2:  # sim commands for real envs that are invalid, or for envs that do not exist
            c = _foreign(sample(sim_command_t, rng), rng)
            c.sim_id, c.request_id = sim_id, -rng.randrange(1, 1 << 40)
            c.command = rng.choice([sim_command_t.RESET, sim_command_t.SET_STATE, 42, -3])
            c.env_id = real_env()
            bad = rng.randrange(5)
            if bad == 0 or c.command not in (sim_command_t.RESET, sim_command_t.SET_STATE):
                c.env_id = rng.choice([99, -7, c.env_id])
                if c.env_id >= 0 and c.command in (sim_command_t.RESET, sim_command_t.SET_STATE):
                    c.instruction = "dance"
            elif bad == 1:
                c.instruction = "dance"
            elif bad == 2:
                c.instruction, c.step_limit = rng.choice(instructions), rng.choice([0, -5])
            elif bad == 3:
                c.instruction, c.step_limit, c.warmup_steps = rng.choice(instructions), 50, rng.choice([-1, 10 ** 6])
            else:
                c.command, c.instruction, c.step_limit = sim_command_t.SET_STATE, rng.choice(instructions), 50
                c.state = sample(physics_state_t, rng, n=rng.choice([1, 3]))
                c.state.qpos = [nan] * c.state.nq
            yield SIM_CMD, c.encode()
        elif k == 3:  # observations: NaN everywhere, real sim id with unknown envs or episodes
            o = _foreign(sample(observation_t, rng), rng)
            o.sim_id = rng.choice([sim_id, o.sim_id])
            o.env_id, o.episode_id, o.queued_actions = env(), unknown_episode(), 0
            o.eef_pos, o.joint_pos = [nan, inf, -inf], [nan] * o.n_joints
            o.state.qpos = [nan] * o.state.nq
            o.step = rng.choice([0, -1, 10 ** 9])
            o.instruction = rng.choice(instructions + ["fly to the moon"])
            yield OBS, o.encode()
        elif k == 4:  # forged heartbeats: the real sim's id with other tasks / envs
            s = sample(sim_info_t, rng, n=rng.choice([1, 3, 12]))
            s.sim_id = rng.choice([sim_id, sim_id, f"fuzz-{rng.randrange(1 << 20)}"])
            s.n_envs = len(s.env_status)
            yield SIM_INFO, s.encode()
        elif k == 5:  # forged events of the real sim for episodes and requests nobody has
            e = sample(event_t, rng)
            e.sim_id, e.env_id, e.episode_id = sim_id, env(), unknown_episode()
            e.request_id = -rng.randrange(1, 1 << 40)
            e.type = rng.choice([event_t.REJECTED_INPUT, event_t.ERROR, event_t.EPISODE_END,
                                 event_t.EPISODE_START, event_t.STALL, 99])
            yield EVENT, e.encode()
        elif k == 6:  # sample requests with absurd counts
            r = _foreign(sample(action_sample_request_t, rng), rng)
            r.n_samples = rng.choice([0, -1, 10 ** 6, (1 << 31) - 1])
            r.observation.state.qpos = [nan] * r.observation.state.nq
            yield SAMPLE_REQUEST, r.encode()
        else:  # every type on every channel (foreign ids)
            yield rng.choice(channels), _foreign(sample(rng.choice(kinds), rng), rng).encode()
