"""KDE estimators of I(A;L|s) from action samples, and chunk -> feature reducers (pure numpy).

    .venv/bin/python -c 'import numpy as np, cmi_estimators as ce
    x = np.random.default_rng(0).normal(size=(10, 32, 3)) + 6 * np.arange(10)[:, None, None]
    print(ce.estimate(x, "loo_shared")["cmi"], ce.estimate(x, "paper")["cmi"])'

Samples are shaped (L, N, d): N samples for each of L instructions at one state (equal counts).
Every estimator returns {H_pooled, H_cond, H_cond_per_instruction (L,), cmi_per_instruction (L,),
cmi, cmi_normalized, cmi_normalized_entropy, ...}; entropies in nats. docs/cmi.md has the formulas
and the bias study.

Two normalisations: `cmi_normalized` = cmi / log L (loo_*: the maximum of I(A;L|s) for L
equiprobable instructions) and `cmi_normalized_entropy` = cmi / H(A|s), the paper's normalised
variant (eq. "norm-cmi"), with H(A|s) = `H_pooled`, the language-marginalised action entropy that
the estimator already computes from the same samples (loo_*: -mean_{l,i} log p(a_li), p the
mixture of the L leave-one-out conditional KDEs; paper: its pooled-set entropy). H(A|s) is a
differential entropy: it has no fixed sign (it shifts by sum_d log c_d when the features are
scaled by c), so the ratio is reported only where H(A|s) > 0 and is None otherwise
(`entropy_ratio`); callers count those.

- `loo_shared` (default, consistent): features scaled per dimension by the pooled
  within-instruction std (constant dimensions dropped); ONE Gaussian-kernel bandwidth for every
  term, by leave-one-out likelihood cross-validation over all samples (of their instruction's
  density); leave-one-out densities with a second-order bias correction; the mixture form
  I = mean_{l,i} [log p(a_li|l) - log p(a_li)], p(a) = (1/L) sum_l p(a|l); clipped to
  [0, log L]; normalised by log L (its maximum); `cmi_over_H_pooled` kept for parity.
  The kernels of instruction l's samples are h * (spread_l / mean spread) wide (the same kernels
  in every term); `loo_fixed` is the same with literally one width (biased low when
  instructions change the spread, not the mean).
- `paper`: the paper's reference formula in float32 (biased; offered for parity).
"""
from __future__ import annotations

import math
import sys

import numpy as np

ESTIMATORS = ("loo_shared", "loo_fixed", "paper")
FEATURES = ("endpoint", "endpoint_grip", "first_action", "flat")
H_GRID = np.exp(np.linspace(np.log(0.02), np.log(2.0), 41))  # LOO-CV bandwidths, pooled-std units
CONST_STD = 1e-9       # a feature dimension with pooled std below this is constant: dropped


# ---------------------------------------------------------------------------- features
def reduce(chunks: np.ndarray, feature: str = "endpoint") -> np.ndarray:
    """(L, N, horizon, 7) action chunks -> (L, N, d) features.

    endpoint: sum of the xyz deltas (the chunk's end-point displacement, DESIGN default), d = 3;
    endpoint_grip: + the mean gripper command, d = 4; first_action: the first 7-D action;
    flat: the whole chunk, d = horizon * 7 (high-dimensional: KDE needs far more samples)."""
    c = np.asarray(chunks, np.float64)
    if c.ndim != 4 or c.shape[-1] < 7:
        raise ValueError(f"chunks of shape {c.shape}, expected (L, N, horizon, 7)")
    if feature == "endpoint":
        return c[..., :3].sum(axis=2)
    if feature == "endpoint_grip":
        return np.concatenate([c[..., :3].sum(axis=2), c[..., 6:7].mean(axis=2)], axis=-1)
    if feature == "first_action":
        return c[:, :, 0, :]
    if feature == "flat":
        if c.shape[2] * c.shape[3] > 10:
            print(f"warning: feature 'flat' is {c.shape[2] * c.shape[3]}-dimensional: KDE with "
                  f"{c.shape[1]} samples per instruction is unreliable there", file=sys.stderr)
        return c.reshape(c.shape[0], c.shape[1], -1)
    raise ValueError(f"unknown feature {feature!r} (one of {', '.join(FEATURES)})")


# ---------------------------------------------------------------------------- helpers
def _lse(a: np.ndarray, axis: int) -> np.ndarray:
    m = np.max(a, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    return np.squeeze(m, axis) + np.log(np.sum(np.exp(a - m), axis=axis))


def _check(x) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 3 or x.shape[0] < 2 or x.shape[1] < 2 or x.shape[2] < 1:
        raise ValueError(f"samples of shape {x.shape}, expected (L >= 2, N >= 2, d >= 1)")
    if not np.isfinite(x).all():
        raise ValueError("non-finite samples")
    return x


def entropy_ratio(cmi: float, h_marginal: float | None) -> float | None:
    """cmi / H(A|s) where H(A|s) > 0, else None (undefined: a non-positive differential entropy)."""
    if h_marginal is None or not math.isfinite(h_marginal) or h_marginal <= 0:
        return None
    return float(cmi) / float(h_marginal)


# ---------------------------------------------------------------------------- loo_shared
def scales(x: np.ndarray) -> np.ndarray:
    """Per-dimension scale of (L, N, d) samples: the pooled within-instruction std, floored at
    1e-3 x the pooled std (a policy deterministic per instruction); 0 marks a constant dim."""
    pooled = x.reshape(-1, x.shape[2]).std(axis=0, ddof=1)
    within = np.sqrt(x.var(axis=1, ddof=1).mean(axis=0))
    return np.where(pooled > CONST_STD, np.maximum(within, 1e-3 * pooled), 0.0)


def cv_bandwidth(d2: np.ndarray, n_l: int, n: int, dim: int, rel: np.ndarray,
                 grid: np.ndarray = H_GRID) -> float:
    """The h of `grid` maximising the mean leave-one-out log likelihood of the per-instruction
    sets (the N-sample densities, where KDE variance matters most); set l's kernels have width
    h * rel[l]. d2: (L*N, L*N) squared distances."""
    blocks = np.stack([d2[l * n:(l + 1) * n, l * n:(l + 1) * n] for l in range(n_l)])
    off = ~np.eye(n, dtype=bool)
    dd = blocks[:, off].reshape(n_l, n, n - 1) / (rel[:, None, None] ** 2)
    lls = [np.mean(_lse(-dd / (2 * h * h), 2) - dim * np.log(h * rel)[:, None]) for h in grid]
    return float(grid[int(np.argmax(lls))])


def loo_shared(samples, bandwidth: float | None = None, adapt: float = 1.0) -> dict:
    """Consistent KDE estimate of I(A;L|s) from (L, N, d) samples (see docs/cmi.md).

    bandwidth: the shared h in scaled units (None = cross-validated); adapt: the kernels of
    instruction l's samples have width h * (spread_l / mean spread)^adapt (0 = one width)."""
    x = _check(samples).astype(np.float64)
    n_l, n, _ = x.shape
    s = scales(x)
    keep = s > 0
    log_l = math.log(n_l)
    if not keep.any():                   # every sample identical: the instruction changes nothing
        return {"H_pooled": None, "H_cond": None, "H_cond_per_instruction": [None] * n_l,
                "cmi_per_instruction": [0.0] * n_l, "cmi": 0.0, "cmi_normalized": 0.0,
                "cmi_normalized_entropy": None, "cmi_over_H_pooled": None, "bandwidth": None, "dims_used": 0,
                "estimator": "loo_shared"}
    flat = x.reshape(n_l * n, -1)[:, keep]
    z = (flat - flat.mean(axis=0)) / s[keep]
    dim, m = z.shape[1], n_l * n
    sq = np.sum(z * z, axis=1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2 * z @ z.T, 0.0)
    # spread of each instruction's set (geometric mean of its per-dim stds, scaled units)
    spread = np.exp(np.log(np.maximum(z.reshape(n_l, n, dim).std(axis=1, ddof=1), 1e-3)).mean(axis=1))
    rel = (spread / np.exp(np.log(spread).mean())) ** adapt
    h = float(bandwidth) if bandwidth else cv_bandwidth(d2, n_l, n, dim, rel)
    hk = np.repeat(h * rel, n)[None, :]                            # width of each kernel (column)
    logk = -d2 / (2 * hk * hk) - dim * np.log(hk) - 0.5 * dim * math.log(2 * math.pi)
    np.fill_diagonal(logk, -np.inf)      # leave one out
    blocks = logk.reshape(m, n_l, n)     # [sample, instruction l', its samples]
    own = np.repeat(np.arange(n_l), n)
    rows = np.arange(m)
    cnt = np.full((m, n_l), float(n))
    cnt[rows, own] = n - 1
    with np.errstate(divide="ignore", invalid="ignore"):
        log_p = _lse(blocks, 2) - np.log(cnt)                     # log p(a | l') (m, L)
        log_m2 = _lse(2 * blocks, 2) - np.log(cnt)                # log mean K^2
        rel = np.maximum(np.expm1(np.clip(log_m2 - 2 * log_p, -700, 700)), 0.0) / (cnt - 1)
        # second-order (delta-method) bias correction: E log p_hat ~ log p - Var/(2 p^2)
        log_cond = log_p[rows, own] + 0.5 * rel[rows, own]        # log p(a_li | l)
        log_mix0 = _lse(log_p, 1)
        rel_mix = np.exp(_lse(np.log(rel) + 2 * log_p, 1) - 2 * log_mix0)
        log_mix = log_mix0 - log_l + 0.5 * rel_mix                # log p(a_li)
    jac = float(np.sum(np.log(s[keep])))                           # back to feature units
    h_cond_l = -log_cond.reshape(n_l, n).mean(axis=1) + jac
    h_pool_l = -log_mix.reshape(n_l, n).mean(axis=1) + jac
    per_l = h_pool_l - h_cond_l                                   # mean_i [log p(a|l) - log p(a)]
    h_pooled, h_cond = float(h_pool_l.mean()), float(h_cond_l.mean())
    cmi = float(min(max(per_l.mean(), 0.0), log_l))
    return {"H_pooled": h_pooled, "H_cond": h_cond, "H_cond_per_instruction": h_cond_l.tolist(),
            "cmi_per_instruction": per_l.tolist(), "cmi": cmi, "cmi_normalized": cmi / log_l,
            "cmi_normalized_entropy": entropy_ratio(cmi, h_pooled),
            "cmi_over_H_pooled": cmi / h_pooled if h_pooled > 0 else None,
            "bandwidth": h, "kernel_width_per_instruction": (h * rel).tolist(),
            "dims_used": int(dim), "estimator": "loo_shared"}


# ---------------------------------------------------------------------------- paper
def paper_entropy(x: np.ndarray) -> np.float32:
    """The paper's KDE entropy of one (M, d) set, float32: own h, self term included, no 1/h^d."""
    x = np.asarray(x, np.float32)
    m, d = x.shape
    h = np.float32(np.mean(np.std(x, axis=0, ddof=1))) * np.float32(m ** (-1.0 / (d + 4)))
    d2 = np.sum((x[:, None, :] - x[None, :, :]) ** 2, axis=-1)
    dens = np.mean(np.exp(-d2 / (np.float32(2) * h * h)), axis=1)
    return np.float32(-np.mean(np.log(dens + np.float32(1e-8))))


def paper(samples) -> dict:
    """The paper's estimator: H(pooled) - mean_l H(l), each with its own bandwidth."""
    x = _check(samples).astype(np.float32)
    n_l = x.shape[0]
    h_pooled = paper_entropy(x.reshape(-1, x.shape[2]))
    h_l = np.array([paper_entropy(x[l]) for l in range(n_l)], np.float32)
    h_cond = np.float32(np.mean(h_l))
    cmi = max(np.float32(0), h_pooled - h_cond)
    per_l = np.maximum(np.float32(0), h_pooled - h_l)   # the paper's per-(s, l) cell
    return {"H_pooled": float(h_pooled), "H_cond": float(h_cond),
            "H_cond_per_instruction": h_l.astype(float).tolist(),
            "cmi_per_instruction": per_l.astype(float).tolist(), "cmi": float(cmi),
            "cmi_normalized": float(cmi / h_pooled) if h_pooled > 0 else 0.0,
            "cmi_normalized_entropy": entropy_ratio(float(cmi), float(h_pooled)),
            "estimator": "paper"}


def estimate(samples, estimator: str = "loo_shared") -> dict:
    if estimator == "loo_shared":
        return loo_shared(samples)
    if estimator == "loo_fixed":
        return dict(loo_shared(samples, adapt=0.0), estimator="loo_fixed")
    if estimator == "paper":
        return paper(samples)
    raise ValueError(f"unknown estimator {estimator!r} (one of {', '.join(ESTIMATORS)})")
