"""What an evaluation's rollouts were run with: <out>/provenance.json and summary.json's "provenance".

    import eval_provenance as prov
    p = prov.read_provenance(Path("runs/demo/base/provenance.json"))   # {} if there is none
    prov.summary_provenance(p, records)      # the policy, sim builds used, code commit, seed, protocol

The policy's announcement (policy_info_t: checkpoint, weights sha256, backend, noise scale, ...) is
recorded as policy_dict; two announcements are "the same policy" when their IDENTITY fields agree
(check_same_policy refuses a resume into an --out of another policy). Used by tools/evaluate.py and
tools/merge_eval.py (docs/evaluation.md "Provenance").
"""
from __future__ import annotations

import json
from pathlib import Path

from cli import UserError

PROVENANCE = "provenance.json"   # <out>/provenance.json: what the rollouts of out/ were run with
PROVENANCE_VERSION = 1
POLICY_GRACE_S = 5.0   # rollouts answered this long without a policy announcement: warn (once)
POLICY_FIELDS = ("policy_id", "backend", "checkpoint", "weights_sha256", "noise_scale", "n_execute", "seed",
                 "answer", "code_commit")   # policy_info_t, as recorded
IDENTITY = ("weights_sha256", "backend", "checkpoint", "noise_scale", "n_execute", "seed")   # "the same policy"


SERVING_KEYS = ("lift_steps", "switched_checkpoint", "switched_sha256")   # serve_policy.py's options, announced


def serving_of(checkpoint: str) -> tuple[str, dict]:
    """(checkpoint path, serving options) of an announced local checkpoint: serve_policy.py announces
    --lift-steps N and --switched-checkpoint DIR as 'PATH {"lift_steps":N,"switched_checkpoint":DIR,
    "switched_sha256":...}' ({}: none; a tail with other keys is not ours, e.g. a --policy's arguments)."""
    path, sep, tail = (checkpoint or "").rpartition(" {")
    if sep:
        try:
            opts = json.loads("{" + tail)
        except ValueError:
            opts = None
        if isinstance(opts, dict) and opts and set(opts) <= set(SERVING_KEYS):
            return path, opts
    return checkpoint, {}


def lift_of(checkpoint: str) -> tuple[str, int]:
    """(checkpoint path, lift steps) of an announced local checkpoint (0: no lift)."""
    path, opts = serving_of(checkpoint)
    n = opts.get("lift_steps")
    return path, n if isinstance(n, int) and n > 0 else 0


def switched_of(checkpoint: str) -> tuple[str, str]:
    """(switched checkpoint, its weights sha256) of an announcement with --switched-checkpoint, else ("", "")."""
    opts = serving_of(checkpoint)[1]
    return str(opts.get("switched_checkpoint") or ""), str(opts.get("switched_sha256") or "")


def policy_dict(m) -> dict:
    """The recorded fields of a policy_info_t (utime is volatile: not recorded)."""
    return {f: getattr(m, f) for f in POLICY_FIELDS}


def policy_identity(p: dict) -> tuple:
    return tuple(p.get(f) for f in IDENTITY)


def describe(p: dict) -> str:
    """One policy for an error line: checkpoint, weights digest and the settings that differ between runs."""
    return (f"{p.get('backend')} {p.get('checkpoint')!r} (weights sha256 {p.get('weights_sha256') or '-'}, "
            f"noise scale {p.get('noise_scale')}, n_execute {p.get('n_execute')}, seed {p.get('seed')})")


def check_same_policy(old, new: dict, where: str) -> None:
    """UserError if a recorded policy (None: unknown, accepted) is not the same policy as new."""
    if old is not None and policy_identity(old) != policy_identity(new):
        raise UserError(f"{where} policy {describe(old)}, but the policy on the bus is {describe(new)}; "
                        "use another --out")


def read_provenance(path: Path) -> dict:
    """A provenance.json ({} if there is none; UserError if it is unreadable)."""
    if not path.exists():
        return {}
    try:
        p = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: unreadable: {e}; move it away (or use another --out)") from None
    if not isinstance(p, dict):
        raise UserError(f"{path}: not a provenance record; move it away (or use another --out)")
    return p


def sim_entry(s) -> dict:
    """A sim's provenance: its id, build (sim_info_t.version, e.g. "resteer-sim 0.1.0") and scene."""
    return {"sim_id": s.sim_id, "version": s.version, "scene": s.scene}


def summary_provenance(prov: dict, records: list[dict]) -> dict:
    """summary.json's provenance from a provenance.json dict and the records it covers: identical for two
    runs of the same policy and code. Sims are named by build and scene only (which sim ids, hosts or envs
    ran a rollout changes no result; <out>/provenance.json and run_stats.json keep the ids)."""
    return {"policy": prov["policy"], "sims": [{"version": v, "scene": sc} for v, sc in sorted(builds_used(prov, records))],
            "evaluator_commit": prov["evaluator_commit"], "seed": prov["seed"], "protocol": prov["protocol"],
            "format_version": PROVENANCE_VERSION}


def builds_used(prov: dict, records: list[dict]) -> set:
    """{(version, scene)} of the sims that ran records ("unknown" for a sim whose heartbeat was never recorded)."""
    used = {r.get("sim_id") for r in records}
    builds = {(e["version"], e["scene"]) for sid, e in prov["sims"].items() if sid in used}
    if used - set(prov["sims"]):
        builds.add(("unknown", "unknown"))
    return builds
