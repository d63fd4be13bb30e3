"""Bias study: both CMI estimators on Gaussian mixtures whose I(A;L) is known (markdown table).

    .venv/bin/python bench/cmi_bias.py                      # the table of docs/cmi.md
    .venv/bin/python bench/cmi_bias.py --seeds 20 --samples 64

Each case: L = 10 instructions, N samples per instruction of a d = 3 isotropic Gaussian with
mean mu_l and std sigma_l (1 unless said). The truth I(A;L) = mean_l E_{a~p_l}[log p_l(a) - log p(a)], with
p = (1/L) sum_l p_l, is computed by Monte Carlo with the true densities (2e4 draws per
component; analytic values in the `analytic` column where they exist). tests/test_cmi.py uses
these same cases.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import cmi_estimators as ce

L, D = 10, 3


def _spread(n: int, sep: float, seed: int = 7) -> np.ndarray:
    """n means in 3-D at pairwise distance >= sep (rejection sampling, fixed seed)."""
    rng = np.random.default_rng(seed)
    pts: list = []
    while len(pts) < n:
        p = rng.uniform(-1.6 * sep, 1.6 * sep, D)
        if all(np.linalg.norm(p - q) >= sep for q in pts):
            pts.append(p)
    return np.array(pts)


def _line(spacing: float) -> np.ndarray:
    m = np.zeros((L, D))
    m[:, 0] = spacing * np.arange(L)
    return m


def _groups(n_groups: int, sep: float = 12.0) -> np.ndarray:
    centres = _spread(n_groups, sep)
    return centres[np.arange(L) % n_groups]


ONES = np.ones(L)
# name -> (means (L, D), stds (L,), analytic I or None)
CASES = {
    "blind (all identical)": (np.zeros((L, D)), ONES, 0.0),
    "2 groups of 5": (_groups(2), ONES, math.log(2)),
    "5 groups of 2": (_groups(5), ONES, math.log(5)),
    "line, 1 sigma apart": (_line(1.0), ONES, None),
    "line, 3 sigma apart": (_line(3.0), ONES, None),
    "same mean, std 0.5..2": (np.zeros((L, D)), np.geomspace(0.5, 2.0, L), None),
    "determined (10 apart)": (_spread(L, 12.0), ONES, math.log(L)),
}


def _log_dens(a: np.ndarray, means: np.ndarray, stds: np.ndarray) -> np.ndarray:
    """log N(a; mu_l, sigma_l^2 I) for every a (M, D) and l: (M, L)."""
    d2 = ((a[:, None, :] - means[None]) ** 2).sum(-1) / stds ** 2
    return -0.5 * d2 - D * np.log(stds) - 0.5 * D * math.log(2 * math.pi)


def truth(means: np.ndarray, stds: np.ndarray, draws: int = 20000, seed: int = 12345) -> float:
    rng = np.random.default_rng(seed)
    tot = 0.0
    for l in range(L):
        a = means[l] + stds[l] * rng.normal(size=(draws, D))
        ld = _log_dens(a, means, stds)
        mix = np.logaddexp.reduce(ld, axis=1) - math.log(L)
        tot += float(np.mean(ld[:, l] - mix))
    return tot / L


def draw(means: np.ndarray, stds: np.ndarray, n: int, seed: int) -> np.ndarray:
    """(L, n, D) samples of a case."""
    rng = np.random.default_rng(seed)
    return means[:, None, :] + stds[:, None, None] * rng.normal(size=(L, n, D))


@dataclass
class Args:
    seeds: int = 10      # sample draws per case (seeds 0 .. seeds-1)
    samples: int = 32    # samples per instruction (N)


def table(args: Args) -> str:
    lines = [f"N = {args.samples} per instruction, L = {L}, d = {D}, {args.seeds} seeds (mean ± sd, min..max)", "",
             "| case | truth (MC) | analytic | " + " | ".join(ce.ESTIMATORS) + " |",
             "|---|---|---|" + "---|" * len(ce.ESTIMATORS)]
    for name, (means, stds, exact) in CASES.items():
        t = truth(means, stds)
        v = {e: np.array([ce.estimate(draw(means, stds, args.samples, s), e)["cmi"]
                          for s in range(args.seeds)])
             for e in ce.ESTIMATORS}
        f = lambda x: f"{x.mean():.3f} ± {x.std():.3f} ({x.min():.2f}..{x.max():.2f})"  # noqa: E731
        lines.append(f"| {name} | {t:.3f} | {'-' if exact is None else f'{exact:.3f}'} | "
                     + " | ".join(f(v[e]) for e in ce.ESTIMATORS) + " |")
    return "\n".join(lines)


def main(args: Args) -> int:
    print(table(args))
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
