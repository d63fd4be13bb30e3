"""A toy policy for tools/serve_policy.py --policy (the Python policy API, docs/own_policy.md).

    .venv/bin/python tools/serve_policy.py --policy policy/examples/toy_policy.py:ToyPolicy &
    .venv/bin/python tools/serve_policy.py --policy policy.examples.toy_policy:ToyPolicy --policy-kwargs '{"radius": 0.15}' &

It solves no task: it moves the end effector toward a point above the table that depends on the
prompt (one of 8 directions around `center`, `radius` m away), gripper open, no rotation.
infer() is deterministic; sample() adds seeded Gaussian noise (`noise`) to the same chunk, so the
CMI between prompt and action is high where the directions differ. Cheap: numpy only.
"""
from __future__ import annotations

import zlib

import numpy as np

STEP_M = 0.05   # OSC_POSE: an action value of 1 moves the end effector 0.05 m per control step


class ToyPolicy:
    def __init__(self, radius: float = 0.1, center=(0.0, 0.0, 1.1), horizon: int = 10, gain: float = 0.5,
                 noise: float = 0.1):
        if horizon < 1 or radius < 0 or noise < 0:
            raise ValueError(f"want horizon >= 1, radius >= 0, noise >= 0; got {horizon}, {radius}, {noise}")
        self.radius, self.center = float(radius), np.asarray(center, np.float64)
        self.horizon, self.gain, self.noise = int(horizon), float(gain), float(noise)

    def target(self, prompt: str) -> np.ndarray:
        """The prompt's point: one of 8 directions around center (crc32, not hash(): stable across runs)."""
        angle = 2 * np.pi * (zlib.crc32(prompt.encode()) % 8) / 8
        return self.center + self.radius * np.array([np.cos(angle), np.sin(angle), 0.0])

    def infer(self, obs: dict) -> dict:
        """{"actions": (horizon, 7)}: a proportional move toward the target, rolled out open loop."""
        pos = np.asarray(obs["observation/state"], np.float64)[:3].copy()
        goal = self.target(str(obs["prompt"]))
        actions = np.zeros((self.horizon, 7), np.float32)
        for t in range(self.horizon):
            a = np.clip((goal - pos) / STEP_M * self.gain, -1, 1)
            actions[t, :3] = a
            actions[t, 6] = -1.0   # gripper open
            pos += a * STEP_M      # where that action should take it
        return {"actions": actions}

    def sample(self, obs: dict, n: int, seed: int) -> np.ndarray:
        """(n, horizon, 7): infer's chunk + N(0, noise^2) on the position deltas; a function of (obs, n, seed)."""
        base = self.infer(obs)["actions"]
        rng = np.random.default_rng(seed)
        out = np.repeat(base[None], n, axis=0)
        out[:, :, :3] += rng.normal(0.0, self.noise, size=(n, self.horizon, 3)).astype(np.float32)
        return np.clip(out, -1, 1)

    def reset(self) -> None:
        """Nothing to forget: the toy is stateless."""
