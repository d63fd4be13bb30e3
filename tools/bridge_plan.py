r"""SteerGen's bridge planning (pure): waypoints between poses and which bridges to run.

    .venv/bin/python -c "import bridge_plan as b, numpy as np; \
        q = np.array([0, 1, 0, 0.]); print(b.n_waypoints(np.zeros(3), q, np.array([0.1, 0, 0]), q))"   # 21

Used by tools/steergen.py (which executes the plan in the sim); the rules are in its docstring.
`plan` and `select` read the fields they need from steergen's Args.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from cli import UserError
from waypoints import mat2axisangle, quat2mat

# object carried by each task that carries one (stage_matched pairs tasks carrying the same one)
OBJECT_OF_TASK = {1: "bowl", 3: "bowl", 4: "bowl", 5: "bowl", 6: "cream_cheese", 7: "wine_bottle", 8: "wine_bottle"}


# ---------------------------------------------------------------- geometry (pure)
def quat_dist(q1, q2) -> float:
    """|q1 - q2| with q2's sign chosen nearer q1 (= 2 sin(angle / 4) for unit quaternions)."""
    q1, q2 = np.asarray(q1, float), np.asarray(q2, float)
    return float(min(np.linalg.norm(q1 - q2), np.linalg.norm(q1 + q2)))


def slerp(q0, q1, t: float) -> np.ndarray:
    q0, q1 = np.asarray(q0, float) / np.linalg.norm(q0), np.asarray(q1, float) / np.linalg.norm(q1)
    d = float(q0 @ q1)
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9999995:
        q = q0 + t * (q1 - q0)
    else:
        th = math.acos(d)
        q = (math.sin((1 - t) * th) * q0 + math.sin(t * th) * q1) / math.sin(th)
    return q / np.linalg.norm(q)


def n_waypoints(p0, q0, p1, q1, max_pos=0.005, max_quat=0.05) -> int:
    """Waypoints incl. both ends so that neighbours are <= max_pos m and <= max_quat apart."""
    d = float(np.linalg.norm(np.asarray(p1, float) - np.asarray(p0, float)))
    ang = 4 * math.asin(min(1.0, quat_dist(q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)) / 2))
    seg = max(1, math.ceil(d / max_pos - 1e-9), math.ceil(ang / (4 * math.asin(max_quat / 2)) - 1e-9))
    return seg + 1


def waypoints(p0, q0, p1, q1, max_pos=0.005, max_quat=0.05) -> np.ndarray:
    """(n, 7): position on the straight line, orientation by SLERP, evenly in t."""
    n = n_waypoints(p0, q0, p1, q1, max_pos, max_quat)
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    return np.array([np.r_[p0 + t * (p1 - p0), slerp(q0, q1, t)] for t in np.linspace(0, 1, n)])


def pose_err(p, q, pose) -> float:
    """7-D pose error: norm of (position difference m, sign-aligned quaternion difference)."""
    return math.hypot(float(np.linalg.norm(np.asarray(p) - pose[:3])), quat_dist(q, pose[3:]))


def track_action(p, q, pose, grip: float) -> np.ndarray:
    a = np.zeros(7)
    a[:3] = np.clip((pose[:3] - np.asarray(p)) / 0.05, -1, 1)
    a[3:6] = np.clip(mat2axisangle(quat2mat(pose[3:]) @ quat2mat(q).T) / 0.5, -1, 1)
    a[6] = grip
    return a


# ---------------------------------------------------------------- planning (pure)
def parse_steps(s: str) -> list[int]:
    try:
        if ":" in s:
            return list(range(*[int(x) for x in s.split(":")]))
        return [int(x) for x in s.split(",") if x]
    except (ValueError, TypeError):
        raise UserError(f"bad --steps {s!r} (start:stop[:stride] or a comma list)") from None


def parse_pairs(s: str, n_tasks: int) -> list[tuple[int, int]]:
    if s == "all":
        return [(a, b) for a in range(n_tasks) for b in range(n_tasks) if a != b]
    try:
        pairs = [tuple(int(x) for x in p.split("-")) for p in s.split(",") if p]
    except ValueError:
        raise UserError(f"bad --pairs {s!r} (all, or A-B task ids like 3-4,4-3)") from None
    for p in pairs:
        if len(p) != 2 or p[0] == p[1] or not all(0 <= t < n_tasks for t in p):
            raise UserError(f"bad pair {p} in --pairs (two different task ids < {n_tasks})")
    return pairs


def carry_run(a: dict, e: int, grasp_opening_m: float):
    """(first, end) frame indices of episode e's first closed-gripper run that holds an object."""
    f0, n = int(a["episode_frame_start"][e]), int(a["episode_frame_count"][e])
    closed = a["action"][f0:f0 + n, 6] > 0
    i = 0
    while i < n:
        if not closed[i]:
            i += 1
            continue
        j = i
        while j < n and closed[j]:
            j += 1
        if a["gripper_opening_m"][f0 + min(i + 8, j - 1)] > grasp_opening_m:
            return f0 + i, f0 + j
        i = j
    return None


def pose_at(a: dict, f: int) -> np.ndarray:
    return np.r_[a["eef_pos"][f], a["eef_quat"][f]].astype(np.float64)


def ref(a: dict, e: int, f: int) -> dict:
    return {"episode": e, "episode_id": int(a["episode_id"][e]), "frame": f, "step": int(a["step"][f])}


def bridge_gripper(a: dict, e: int, how: str) -> float:
    """A step-matched bridge's gripper command into demo e: its first command (target) or -1 (open)."""
    if how == "open":
        return -1.0
    if how != "target":
        raise UserError(f"unknown --gripper {how!r} (target or open)")
    return 1.0 if a["action"][int(a["episode_frame_start"][e]), 6] > 0 else -1.0


def plan(a: dict, n_tasks: int, args) -> list[dict]:
    """Every bridge of the configuration, in a fixed order (pairs, then sources, then targets)."""
    demos = {t: [e for e in range(len(a["episode_id"])) if a["episode_task_id"][e] == t and a["episode_success"][e]]
             for t in range(n_tasks)}
    out = []

    def add(A, B, src, tgt, grip, cost=None):
        s, t = pose_at(a, src["frame"]), pose_at(a, tgt["frame"])
        out.append({"id": f"{A}-{B}_{src['episode_id']}-{src['step']}_{tgt['episode_id']}-{tgt['step']}",
                    "pair": [A, B], "source": src, "target": tgt, "gripper": grip, "cost": cost,
                    "waypoints": {"count": n_waypoints(s[:3], s[3:], t[:3], t[3:], args.max_pos_m, args.max_quat),
                                  "start": s.tolist(), "end": t.tolist()}})
    for A, B in parse_pairs(args.pairs, n_tasks):
        if args.mode == "step_matched":
            for k in parse_steps(args.steps):
                for ea, eb in list(zip(demos[A], demos[B]))[:args.demo_pairs]:
                    fa, fb = (int(a["episode_frame_start"][e]) + k - int(a["episode_step_start"][e]) for e in (ea, eb))
                    if all(0 <= k - a["episode_step_start"][e] < a["episode_frame_count"][e] for e in (ea, eb)):
                        add(A, B, ref(a, ea, fa), ref(a, eb, fb), bridge_gripper(a, eb, args.gripper))
        elif args.mode == "stage_matched":
            if A not in OBJECT_OF_TASK or OBJECT_OF_TASK.get(B) != OBJECT_OF_TASK[A]:
                continue
            cand = [f for e in demos[B] if (r := carry_run(a, e, args.grasp_opening_m)) for f in range(*r)]
            if len(cand) > args.max_candidates:
                keep = np.unique(np.linspace(0, len(cand) - 1, args.max_candidates).round().astype(int))
                cand = [cand[i] for i in keep]
            for ea in demos[A]:
                r = carry_run(a, ea, args.grasp_opening_m)
                if r is None or not cand:
                    continue
                cost = a["dist_to_go_m"][cand] + np.linalg.norm(a["eef_pos"][cand] - a["eef_pos"][r[0]], axis=1)
                fb = cand[int(np.argmin(cost))]
                add(A, B, ref(a, ea, r[0]), ref(a, int(a["episode"][fb]), fb), 1.0, float(cost.min()))
        else:
            raise UserError(f"unknown --mode {args.mode!r} (step_matched or stage_matched)")
    return out


def select(bridges: list[dict], results: dict, args) -> tuple[set, dict]:
    """Ids of the selected kept bridges, and a summary of the selection."""
    kept = sorted(b["id"] for b in bridges if results.get(b["id"], {}).get("kept"))
    by_id = {b["id"]: b for b in bridges}
    info = {"method": args.select, "kept": len(kept)}
    if args.select == "all":
        return set(kept), dict(info, selected=len(kept))
    if args.select not in ("cmi", "random"):
        raise UserError(f"unknown --select {args.select!r} (all, cmi or random)")
    cmi_ids = None
    if args.tuples:
        try:
            tup = json.loads(Path(args.tuples).read_text())["tuples"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise UserError(f"cannot read low-CMI tuples {args.tuples}: {e}") from None
        tup = sorted(tup, key=lambda t: t["cmi"])[:args.max_tuples or None]   # stable: ties in file order
        near = {}
        for t in tup:
            near.setdefault((int(t["source"]), int(t["target"])), []).append(int(t["step"]))
        cmi_ids = {i for i in kept if any(abs(by_id[i]["source"]["step"] - s) <= args.window
                                          for s in near.get(tuple(by_id[i]["pair"]), []))}
        info.update(tuples=len(tup), cmi_matches=len(cmi_ids))
    if args.select == "cmi":
        if cmi_ids is None:
            raise UserError("--select cmi needs --tuples low_cmi.json")
        return cmi_ids, dict(info, selected=len(cmi_ids))
    m = args.random_keep or (len(cmi_ids) if cmi_ids is not None else -1)
    if m < 0:
        raise UserError("--select random needs --random-keep M or --tuples (for the CMI subset's size)")
    if m > len(kept):
        print(f"warning: --random-keep {m} > {len(kept)} kept bridges; selecting all", file=sys.stderr)
    pick = np.random.default_rng(args.seed).permutation(len(kept))[:m]
    return {kept[i] for i in pick}, dict(info, selected=len(pick))
