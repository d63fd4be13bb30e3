"""Pure parts of SRBC (tools/srbc.py): configuration selection, the collection schedule, mixing.

    import srbc_plan
    configs = srbc_plan.select_eval(records, 0.2, 0.9, "cell", 1, 1)     # {(i, j, k): info}
    missing, planned = srbc_plan.schedule(list(configs), done, 5, 50, 10)  # run `missing`, repeat

No I/O: every function is a deterministic function of its arguments (mixing: of its seed).
"""
from __future__ import annotations

import math

import numpy as np


# ---------------------------------------------------------------------------- selection
def select_eval(records: list[dict], lo: float, hi: float, group: str, min_rollouts: int, min_k: int,
                plain: bool = False) -> dict:
    """{(i, j, k): info} of the cells (or pairs) with success rate in [lo, hi], j != i, k >= min_k
    (plain: the j == i cells instead, the plain rollouts of a task)."""
    stats, ks = {}, {}
    for r in records:
        key = (r["source"], r["target"]) + ((r["k"],) if group == "cell" else ())
        s, c = stats.get(key, (0, 0))
        stats[key] = (s + bool(r["success"]), c + 1)
        ks.setdefault(key, set()).add(r["k"])
    out = {}
    for key, (s, c) in sorted(stats.items()):
        if (key[0] == key[1]) != plain or c < min_rollouts or not lo - 1e-9 <= s / c <= hi + 1e-9:
            continue
        for k in sorted(ks[key]):
            if k >= min_k:
                out[(key[0], key[1], k)] = {"eval_rate": s / c, "eval_rollouts": c}
    return out


def select_cmi(tuples: list[dict], min_k: int) -> dict:
    """{(i, j, k): info} of low-CMI tuples (one configuration per distinct (source, target, step))."""
    out: dict = {}
    for t in tuples:
        key = (t["source"], t["target"], t["step"])
        if key[0] == key[1] or key[2] < min_k:
            continue
        d = out.setdefault(key, {"cmi_tuples": 0, "cmi_min": t["cmi"]})
        d["cmi_tuples"] += 1
        d["cmi_min"] = min(d["cmi_min"], t["cmi"])
    return dict(sorted(out.items()))


# ---------------------------------------------------------------------------- collection schedule
def schedule(configs: list[tuple], done: dict, successes: int, attempts: int, batch: int,
             max_rollouts: int = 0, max_episodes: int = 0, order: str = "config",
             give_up: int = 0) -> tuple[list[tuple], list[tuple]]:
    """(keys to run now, keys planned so far). Batch b holds repeats [b*batch, (b+1)*batch) of
    every configuration with fewer than `successes` successes in batches < b (and, with give_up,
    at least one success once it has had give_up rollouts); it is planned only once batches < b
    are all done, so the plan depends on the outcomes (done: key -> success), never on the order
    they arrived in. Under max_rollouts a batch is listed configuration by configuration
    (order "config": the cap cuts the last configurations off) or repeat by repeat ("repeat": the
    cap spreads over all of them). Finished when the first list is empty."""
    planned, spent = [], 0
    wins, tried = {c: 0 for c in configs}, {c: 0 for c in configs}
    for b in range(math.ceil(attempts / batch)):
        lo, hi = b * batch, min((b + 1) * batch, attempts)
        if max_episodes and sum(min(w, successes) for w in wins.values()) >= max_episodes:
            break
        live = [c for c in configs if wins[c] < successes and not (give_up and tried[c] >= give_up and not wins[c])]
        pairs = ([(c, r) for c in live for r in range(lo, hi)] if order == "config" else
                 [(c, r) for r in range(lo, hi) for c in live])
        keys = [(*c, r) for c, r in (pairs[:max(0, max_rollouts - spent)] if max_rollouts else pairs)]
        spent += len(keys)
        missing = [k for k in keys if k not in done]
        planned += keys
        if missing or not keys:
            return missing, planned
        for k in keys:
            wins[k[:3]] += bool(done[k])
            tried[k[:3]] += 1
    return [], planned


def kept(configs: list[tuple], planned: list[tuple], done: dict, successes: int, max_episodes: int = 0) -> list[tuple]:
    """Each configuration's first `successes` successes (smallest repeats), round-robin, capped."""
    per = {c: [] for c in configs}
    for key in sorted(planned):
        if done[key] and len(per[key[:3]]) < successes:
            per[key[:3]].append(key)
    out = [per[c][n] for n in range(successes) for c in configs if n < len(per[c])]
    return out[:max_episodes] if max_episodes else out


# ---------------------------------------------------------------------------- mixing
def shares(n: int, weights) -> list[int]:
    """n split in proportion to weights (largest remainder, ties to the earlier)."""
    w = np.asarray(weights, float)
    if n <= 0 or w.sum() <= 0:
        return [0] * len(w)
    raw = n * w / w.sum()
    q = np.floor(raw).astype(int)
    q[np.argsort(-(raw - q), kind="stable")[:n - q.sum()]] += 1
    return q.tolist()


def draw(cand: list[dict], n: int, method: str, strata: str, rng) -> list[dict]:
    """n of cand (canonical order) by the mixing method; all of them if n >= len(cand)."""
    if n >= len(cand):
        return list(cand)
    if method == "random":
        return [cand[i] for i in sorted(rng.choice(len(cand), n, replace=False))]
    key = {"pair": lambda e: (e["source"], e["target"]), "target": lambda e: (e["target"],),
           "config": lambda e: (e["source"], e["target"], e["k"])}[strata]
    groups: dict = {}
    for e in cand:
        groups.setdefault(key(e), []).append(e)
    names = sorted(groups)
    sizes = [len(groups[g]) for g in names]
    if method == "stratified":
        q = shares(n, sizes)
    else:  # balanced: equal counts per stratum, capped by its size, the rest water-filled
        q, left, open_ = [0] * len(names), n, list(range(len(names)))
        while left and open_:
            each = left // len(open_)
            if each == 0:
                for g in sorted(rng.permutation(open_)[:left].tolist()):
                    q[g] += 1
                break
            for g in open_:
                add = min(each, sizes[g] - q[g])
                q[g], left = q[g] + add, left - add
            open_ = [g for g in open_ if q[g] < sizes[g]]
    out = []
    for g, m, size in zip(names, q, sizes):
        out += [groups[g][i] for i in sorted(rng.choice(size, m, replace=False))]
    return out


def mix(episodes: list[dict], ratio: dict, total: int, method: str, strata: str, seed) -> tuple[list[dict], dict]:
    """The SRBC set: per pool its share of total (episodes not drawn yet), shortfalls filled from
    all remaining episodes. Each chosen episode gets "drawn_for" (a pool name or "fill")."""
    if method not in ("random", "stratified", "balanced") or strata not in ("pair", "target", "config"):
        raise ValueError("--mix random|stratified|balanced, --strata pair|target|config")
    rng = np.random.default_rng(seed)
    eid = lambda e: (e["round"], e["source"], e["target"], e["k"], e["repeat"])  # noqa: E731
    episodes = sorted(episodes, key=eid)
    present = [p for p in ratio if any(p in e["pools"] for e in episodes)]
    quota = dict(zip(present, shares(total, [ratio[p] for p in present])))
    chosen, report = {}, {}
    for p in present:
        got = draw([e for e in episodes if p in e["pools"] and eid(e) not in chosen], quota[p], method, strata, rng)
        chosen.update({eid(e): dict(e, drawn_for=p) for e in got})
        report[p] = {"available": sum(p in e["pools"] for e in episodes), "quota": quota[p], "drawn": len(got)}
    got = draw([e for e in episodes if eid(e) not in chosen], total - len(chosen), method, strata, rng)
    chosen.update({eid(e): dict(e, drawn_for="fill") for e in got})
    report["fill"] = len(got)
    return [chosen[k] for k in sorted(chosen)], report
