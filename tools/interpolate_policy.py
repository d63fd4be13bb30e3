r"""A policy whose weights lie on the line between two checkpoints: (1 - alpha) * A + alpha * B.

    .venv/bin/python tools/interpolate_policy.py --a ckpt/resteer_conv_w4_s0/policy --b ckpt/base/policy \
        --alpha 0.3 --out runs/wise/w4_a30/policy

Weight-space interpolation of a fine-tuned policy (A) toward the one it was fine-tuned from (B; any
ancestor): it trades some of what the fine-tune learned for plain-task skill the fine-tune forgot
(WiSE-FT, Wortsman et al. 2022). No data, no training, deterministic: the same inputs give the same bytes.
Both checkpoints must have the same model configuration, vocabulary, instruction list and normalisation
(one lineage of fine-tunes keeps them); otherwise an error names what differs. The output is an
ordinary policy checkpoint (policy/model.py's format) whose info records both parents (path, weights
sha256, their own info), alpha, and the oracle either parent's training data used, so every tool that
reads provenance (steer_scores.oracle_of, results_index) sees it. Written atomically.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

import cli
from cli import UserError
from policy import model as pm
from steer_scores import oracle_of

FORMAT, FORMAT_VERSION = "resteer-interpolated-policy", 1
SAME = ("model", "vocab", "instructions", "norm")   # config keys both parents must share


@dataclass
class Args:
    a: str = ""          # checkpoint A (the fine-tuned policy): weight 1 - alpha
    b: str = ""          # checkpoint B (its ancestor, e.g. ckpt/base/policy): weight alpha
    alpha: float = 0.3   # share of B in [0, 1]: 0 = A's weights, 1 = B's
    out: str = ""        # output checkpoint directory (replaced atomically)

    def check(self) -> None:
        for flag in ("a", "b", "out"):
            if not getattr(self, flag):
                raise UserError(f"--{flag} is required")
        if not (0.0 <= self.alpha <= 1.0):
            raise UserError(f"--alpha {self.alpha}: must be in [0, 1]")
        cli.out_dir("--out", self.out)


def parent(path: str) -> tuple[dict, pm.FlowPolicy]:
    """(config.json, policy) of a checkpoint directory; UserError if it is not a valid one."""
    try:
        pol = pm.load(path)
    except pm.CheckpointError as e:
        raise UserError(str(e)) from None
    return json.loads((Path(path) / pm.CONFIG).read_text()), pol


def interpolate(a: pm.FlowPolicy, b: pm.FlowPolicy, alpha: float) -> dict:
    """State dict (1 - alpha) * a + alpha * b, computed in float64 and stored as float32."""
    sa, sb = a.state_dict(), b.state_dict()
    return {k: torch.from_numpy(((1.0 - alpha) * sa[k].double() + alpha * sb[k].double())
                                .float().numpy()) for k in sa}


def main(args: Args) -> int:
    args.check()
    (ca, pa), (cb, pb) = parent(args.a), parent(args.b)
    for key in SAME:
        if ca.get(key) != cb.get(key):
            raise UserError(f"{args.a} and {args.b} differ in {key!r}: not one lineage, cannot interpolate")
    pa.load_state_dict(interpolate(pa, pb, args.alpha))
    oracle = oracle_of(args.a) or oracle_of(args.b)
    parents = {name: {"path": p, "sha256": c["files"][pm.WEIGHTS], "info": c.get("info", {})}
               for name, p, c in (("a", args.a, ca), ("b", args.b, cb))}
    pa.info = {"format": FORMAT, "format_version": FORMAT_VERSION,
               "config": {"a": args.a, "b": args.b, "alpha": args.alpha, "out": args.out},
               "interpolate": {"alpha": args.alpha, **parents},
               "init": {"path": args.a, "sha256": parents["a"]["sha256"]}}
    if oracle:
        pa.info["oracle"] = oracle
    pa.save(args.out)
    sha = json.loads((Path(args.out) / pm.CONFIG).read_text())["files"][pm.WEIGHTS]
    print(json.dumps({"out": args.out, "alpha": args.alpha, "sha256": sha, "oracle": oracle}))
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
