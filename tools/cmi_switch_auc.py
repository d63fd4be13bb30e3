r"""Does CMI at a switch state predict that switch's success? AUC of CMI vs the rollouts' outcome.

    # an evaluation that records each rollout (a sim and tools/serve_policy.py on the bus):
    .venv/bin/python tools/evaluate.py --quick --record runs/auc/base_logs --out runs/auc/base
    .venv/bin/python tools/cmi_switch_auc.py --eval runs/auc/base --logs runs/auc/base_logs \
        --checkpoint ckpt/base/policy --out runs/auc/cmi_base > auc.md
    .venv/bin/python tools/cmi_switch_auc.py ... --noise-scale 0.5 --feature endpoint_grip   # other CMIs

The premise of CMI-guided SteerGen and SRBC is that a low I(A;L|s) marks a state where the policy will
not follow a new instruction. This tool checks it on the policy's own switches: for every switch rollout
of an evaluation (k > 0, target != source) it takes the first observation at step k from the rollout's
recorded log (the switch state), scores it as tools/cmi.py does (same sampler, seed, --feature,
--estimator, --noise-scale) and compares predictors with the rollout's success:

- toward_target: CMI(s, target), the per-instruction value (the paper's tuple score);
- cmi: I(A;L|s) over all instructions; cmi_over_H: I / H(A|s) (states with H(A|s) <= 0 dropped);
- endpoint_gap: |mean chunk end-point under the target - under the source instruction| (action units,
  xyz; the magnitude that MI, capped at log L, does not see).

AUC = P(predictor of a successful switch > that of a failed one), ties count one half: 0.5 is chance,
> 0.5 means higher CMI goes with success, as the premise says. "within k" compares only switches of the
same switch step (late switches fail more often whatever CMI says); 95 % intervals: --boot resamples of
the rollouts (seeded). Saturated: per-instruction values within 1e-9 of log L (the estimator's ceiling).
Writes <out>/switch_auc.json (config, format version, one row per switch, the AUCs); stdout: a table.
"""
from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

import cli
import cmi
import cmi_estimators as ce
import evaluate
import lcmlog
import srbc
from cli import UserError
from simbus import OBS

from resteer import observation_t

FORMAT_VERSION = 1
PREDICTORS = ("toward_target", "cmi", "cmi_over_H", "endpoint_gap")


@dataclass
class Args:
    eval: str = ""                # evaluation directory (summary.json, rollouts.jsonl or .jsonl.zst)
    logs: str = ""                # its --record directory (one <key>.lcmlog.zst per rollout)
    checkpoint: str = ""          # sample in-process from this policy checkpoint (the evaluated one)
    samples: int = 32             # chunks per instruction and state (N)
    noise_scale: float = 1.0      # flow's initial noise x this (rollouts ran at serve_policy.py's 0.5)
    seed: int = 0                 # sampling seeds derive from (seed, layout seed, step), as tools/cmi.py
    feature: str = "endpoint"     # endpoint | endpoint_grip | first_action | flat
    estimator: str = "loo_shared"  # loo_shared | loo_fixed | paper
    boot: int = 2000              # bootstrap resamples for the 95-percent intervals
    threads: int = 1              # torch threads for sampling
    out: str = "results/switch_auc"  # output directory

    def check(self) -> None:
        cli.in_dir("--eval", self.eval)
        cli.in_dir("--logs", self.logs)
        cli.checkpoint("--checkpoint", self.checkpoint)
        cli.in_range("--samples", self.samples, 2, 4096)
        cli.choice("--feature", self.feature, ce.FEATURES)
        cli.choice("--estimator", self.estimator, ce.ESTIMATORS)
        cmi.check_noise_scale(cmi.Args(noise_scale=self.noise_scale))   # in-process: any finite scale >= 0
        cli.nonneg("--seed", self.seed)
        cli.in_range("--boot", self.boot, 0, 100000)
        cli.in_range("--threads", self.threads, 1, 256)
        cli.out_dir("--out", self.out)


def auc(x: np.ndarray, y: np.ndarray, strata: np.ndarray | None = None) -> float | None:
    """P(x of a positive > x of a negative), ties 1/2; pairs only within a stratum if given."""
    strata = np.zeros(len(x), int) if strata is None else strata
    wins = pairs = 0.0
    for s in np.unique(strata):
        m = strata == s
        pos, neg = x[m & y], x[m & ~y]
        if len(pos) and len(neg):
            d = pos[:, None] - neg[None, :]
            wins += float((d > 0).sum() + 0.5 * (d == 0).sum())
            pairs += d.size
    return wins / pairs if pairs else None


def boot_ci(x, y, strata, n: int, seed: int) -> list | None:
    if not n:
        return None
    rng = np.random.default_rng(seed)
    vals = [auc(x[i], y[i], strata[i]) for i in (rng.integers(0, len(x), len(x)) for _ in range(n))]
    vals = [v for v in vals if v is not None]
    return [float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5))] if vals else None


def switch_state(path: Path, k: int):
    """The first observation at step k of a recorded rollout (None if there is no log or it has none)."""
    if not path.exists():
        return None
    try:
        for ev in lcmlog.read(str(path)):
            if ev.channel == OBS:
                try:
                    o = observation_t.decode(ev.data)
                except Exception:   # a damaged message: not this rollout's state
                    continue
                if o.step == k:
                    return o
    except lcmlog.LogDamage as e:
        print(f"warning: {e}", file=sys.stderr)
    except OSError as e:
        raise UserError(f"cannot read {path}: {e}") from None
    return None


def analyse(rows: list[dict], boot: int, seed: int) -> dict:
    y = np.array([r["success"] for r in rows], bool)
    ks = np.array([r["k"] for r in rows])
    out = {}
    for p in PREDICTORS:
        m = np.array([r[p] is not None for r in rows], bool)
        x = np.array([r[p] if r[p] is not None else np.nan for r in rows], float)
        x, yy, kk = x[m], y[m], ks[m]
        out[p] = {"switches": int(m.sum()), "successes": int(yy.sum()),
                  "auc": auc(x, yy), "auc_ci95": boot_ci(x, yy, np.zeros(len(x), int), boot, seed),
                  "auc_within_k": auc(x, yy, kk), "auc_within_k_ci95": boot_ci(x, yy, kk, boot, seed),
                  "auc_by_k": {str(k): auc(x[kk == k], yy[kk == k]) for k in sorted(set(kk.tolist()))}}
    return out


def main(args: Args) -> int:
    args.check()
    recs, tasks, digest = srbc.load_eval(args.eval)
    switches = sorted((r for r in recs if r["k"] > 0 and r["target"] != r["source"]),
                      key=lambda r: (r["source"], r["target"], r["k"], r["repeat"]))
    if not switches:
        raise UserError(f"--eval {args.eval}: no switch rollouts (k > 0, target != source)")
    cargs = cmi.Args(log="-", checkpoint=args.checkpoint, samples=args.samples, noise_scale=args.noise_scale,
                     seed=args.seed, feature=args.feature, estimator=args.estimator, threads=args.threads)
    sampler = cmi.Sampler(cargs, None)
    log_l = math.log(len(tasks))
    rows, missing, saturated, n_values = [], 0, 0, 0
    prog = cli.Progress()
    for n, r in enumerate(switches):
        key = (r["source"], r["target"], r["k"], r["repeat"])
        o = switch_state(Path(args.logs) / evaluate.record_name(key), r["k"])
        if o is None:
            missing += 1
            continue
        if o.layout_seed != r["seed"]:
            raise UserError(f"{evaluate.record_name(key)}: layout seed {o.layout_seed}, the evaluation has "
                            f"{r['seed']} (logs of another evaluation?)")
        chunks, s, _, _, _ = cmi.sample_and_estimate(o, tasks, sampler, cargs)   # as cmi.score does
        ends = ce.reduce(chunks, "endpoint").mean(axis=1)            # (L, 3) mean chunk end-points
        per = s["cmi_per_instruction"]
        saturated += sum(abs(v - log_l) < 1e-9 for v in per)
        n_values += len(per)
        rows.append({"source": r["source"], "target": r["target"], "k": r["k"], "repeat": r["repeat"],
                     "layout_seed": r["seed"], "success": bool(r["success"]), "toward_target": per[r["target"]],
                     "target_saturated": abs(per[r["target"]] - log_l) < 1e-9, "cmi": s["cmi"],
                     "cmi_over_H": s.get("cmi_normalized_entropy"),
                     "endpoint_gap": float(np.linalg.norm(ends[r["target"]] - ends[r["source"]])),
                     "cmi_per_instruction": per})
        prog(f"switch_auc: {n + 1}/{len(switches)} switch states scored")
    prog.done()
    if not rows:
        raise UserError(f"--logs {args.logs}: none of the {len(switches)} switch rollouts has a recorded log")
    if all(r["success"] for r in rows) and len(rows) < len(switches):
        raise UserError(f"--logs {args.logs}: only successful switches have logs (recorded with --record-success-only?); "
                        "an AUC needs the failed ones too")
    if missing:
        print(f"warning: {missing} of {len(switches)} switch rollouts have no log (or no observation at k)",
              file=sys.stderr)
    res = analyse(rows, args.boot, args.seed)
    sat = {"per_instruction": saturated / n_values, "toward_target": float(np.mean([r["target_saturated"] for r in rows]))}
    config = dict(asdict(args), format_version=FORMAT_VERSION, eval_rollouts_sha256=digest)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    lcmlog.write_atomic(str(Path(args.out) / "switch_auc.json"), (json.dumps(
        {"format": "resteer-switch-auc", "format_version": FORMAT_VERSION, "config": config,
         "switches": len(rows), "missing_logs": missing, "success_rate": float(np.mean([r["success"] for r in rows])),
         "saturated_fraction": sat, "auc": res, "rows": rows}, indent=1, allow_nan=False) + "\n").encode())
    f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    ci = lambda v: "-" if v is None else f"[{v[0]:.2f}, {v[1]:.2f}]"  # noqa: E731
    ks = sorted({r["k"] for r in rows})
    print(f"{len(rows)} switches of {args.eval}, success {np.mean([r['success'] for r in rows]):.3f}; "
          f"CMI {args.feature} / {args.estimator} at noise {args.noise_scale}; saturated at log L: "
          f"{sat['per_instruction']:.0%} of per-instruction values, {sat['toward_target']:.0%} toward the target\n")
    print("| predictor | AUC [95 %] | AUC within k [95 %] | " + " | ".join(f"k = {k}" for k in ks) + " |\n"
          "|---|---|---|" + "---|" * len(ks))
    for p, v in res.items():
        print(f"| {p} | {f(v['auc'])} {ci(v['auc_ci95'])} | {f(v['auc_within_k'])} {ci(v['auc_within_k_ci95'])} | "
              + " | ".join(f(v["auc_by_k"].get(str(k))) for k in ks) + " |")
    print(f"switch_auc: {len(rows)} switches -> {args.out}/switch_auc.json", file=sys.stderr)
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
