"""Layout seeds by purpose: the one place a layout seed (sim_command_t.layout_seed) is derived.

    import seeds
    seeds.demo(seed_base, task, k)                 # tools/collect_demos.py (and resteer_loop --extra-demos)
    seeds.rollout("eval", seed, i, j, k, r)        # tools/evaluate.py (layout_purpose "eval")
    seeds.rollout("srbc", seed + rnd, i, j, k, r)  # tools/srbc.py's training rollouts (via evaluate)

A layout seed is (purpose << PURPOSE_SHIFT) + a within-purpose number < 2**PURPOSE_SHIFT, so
seeds of different purposes never meet, whatever the settings: an evaluation never runs a
layout any training set (demos, extra demos, SRBC rollouts) was collected on. SteerGen and the
CMI state sets make no layouts of their own (they restore demo states / read demo episodes).

- demo (purpose 0): seed_base + 1000 * task + k, k < 1000 -- exactly the values used before
  this module, so the committed demo datasets stay valid.
- eval (1), srbc (2): seed * 10**9 + i * 10**7 + j * 10**5 + k * 100 + r for (source i, target
  j, switch step k, repeat r), i, j < 100, k < 1000, r < 100, seed <= MAX_ROLLOUT_SEED.

Every function raises ValueError for arguments that would leave their purpose's range (the
callers' flag checks use the MAX_* bounds to say so earlier). The largest seed is below 2**51,
so seed * 16 + 15 (evaluate's episode ids) fits an int64 and JSON/float-free Python keeps it exact.
"""
from __future__ import annotations

PURPOSE_SHIFT = 48
SPAN = 1 << PURPOSE_SHIFT                 # within-purpose numbers are in [0, SPAN)
PURPOSES = {"demo": 0, "eval": 1, "srbc": 2}
ROLLOUT_PURPOSES = ("eval", "srbc")       # purposes of tools/evaluate.py's rollouts (--layout-purpose)

MAX_TASKS = 100                           # task indices < 100 (demo: task * 1000 + k)
MAX_DEMOS_PER_TASK = 1000                 # demo k < 1000
MAX_SEED_BASE = SPAN - 1000 * MAX_TASKS   # demo seed_base <= this keeps every demo seed in range
MAX_K, MAX_REPEATS = 1000, 100            # rollout switch step k < 1000, repeat r < 100
MAX_ROLLOUT_SEED = SPAN // 10**9 - 1      # rollout seed <= this keeps every rollout seed in range (281473)


def _check(name: str, v: int, lo: int, hi: int) -> None:
    if type(v) is not int or not lo <= v <= hi:   # bool / numpy ints refused: no silent conversions
        raise ValueError(f"layout seed: {name} = {v!r} outside [{lo}, {hi}]")


def _make(purpose: str, within: int) -> int:
    if purpose not in PURPOSES:
        raise ValueError(f"layout seed: unknown purpose {purpose!r} (one of {', '.join(PURPOSES)})")
    assert 0 <= within < SPAN
    return (PURPOSES[purpose] << PURPOSE_SHIFT) + within


def demo(seed_base: int, task: int, k: int) -> int:
    """The layout seed of demo k of task index `task` (tools/collect_demos.py)."""
    _check("seed_base", seed_base, 0, MAX_SEED_BASE)
    _check("task", task, 0, MAX_TASKS - 1)
    _check("k", k, 0, MAX_DEMOS_PER_TASK - 1)
    return _make("demo", seed_base + 1000 * task + k)


def rollout(purpose: str, seed: int, i: int, j: int, k: int, r: int) -> int:
    """The layout seed of rollout (source i, target j, switch step k, repeat r) of an evaluation-
    style run with --seed `seed` (tools/evaluate.py; purpose "eval" or "srbc")."""
    if purpose not in ROLLOUT_PURPOSES:
        raise ValueError(f"layout seed: {purpose!r} is not a rollout purpose ({', '.join(ROLLOUT_PURPOSES)})")
    _check("seed", seed, 0, MAX_ROLLOUT_SEED)
    _check("source", i, 0, MAX_TASKS - 1)
    _check("target", j, 0, MAX_TASKS - 1)
    _check("k", k, 0, MAX_K - 1)
    _check("repeat", r, 0, MAX_REPEATS - 1)
    return _make(purpose, seed * 10**9 + i * 10**7 + j * 10**5 + k * 100 + r)


def purpose_of(layout_seed: int) -> str:
    """The purpose a layout seed belongs to ("" for none: negative, or past the last purpose)."""
    p = layout_seed >> PURPOSE_SHIFT if layout_seed >= 0 else -1
    return next((name for name, v in PURPOSES.items() if v == p), "")


assert (max(PURPOSES.values()) + 1) * SPAN * 16 < 2**63   # evaluate's episode ids stay int64
