"""SRBC: selection band and pools, the 5-of-50 batch rule and its scheduling independence, labels of a
recorded switch (real sim + expert), mixing sizes/ratios, and a tiny end-to-end round that resumes to
identical outputs."""
import json
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, TASKS, bus_url, sim_daemon

import dataset
import evaluate
import lcmlog
import log_to_dataset
import srbc
import srbc_plan
import train_bc
from cli import UserError


def rec(i, j, k, r, ok):
    return {"source": i, "target": j, "k": k, "repeat": r, "success": ok}


def eval_dir(path: Path, records) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    (path / "rollouts.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    (path / "summary.json").write_text(json.dumps({"task_instructions": TASKS}))
    return path


def test_select_eval_band_edges_and_same_task():
    recs = []
    for n_ok, (i, j, k) in [(2, (0, 1, 10)), (9, (0, 2, 10)), (1, (0, 3, 10)), (10, (0, 4, 10)),
                            (5, (0, 0, 10)), (5, (1, 2, 0)), (5, (1, 2, 20))]:
        recs += [rec(i, j, k, r, r < n_ok) for r in range(10)]
    sel = srbc_plan.select_eval(recs, 0.2, 0.9, "cell", 1, 1)
    # 0.2 and 0.9 are inside, 0.1 and 1.0 outside, j == i never, k = 0 (no switch) dropped by min_k
    assert list(sel) == [(0, 1, 10), (0, 2, 10), (1, 2, 20)]
    assert sel[(0, 1, 10)] == {"eval_rate": 0.2, "eval_rollouts": 10}
    assert list(srbc_plan.select_eval(recs, 0.2, 0.9, "cell", 1, 0)) == [(0, 1, 10), (0, 2, 10), (1, 2, 0), (1, 2, 20)]
    assert srbc_plan.select_eval(recs, 0.2, 0.9, "cell", 11, 1) == {}        # too few rollouts per cell
    # plain: only the j == i cells (a task's own rollouts), the band and min_k as before
    assert list(srbc_plan.select_eval(recs, 0.2, 0.9, "cell", 1, 0, plain=True)) == [(0, 0, 10)]
    single = [rec(t, t, 0, r, r < n) for t, n in [(0, 6), (1, 10), (2, 0)] for r in range(10)]
    assert list(srbc_plan.select_eval(single, 0.0, 1.0, "cell", 1, 0, plain=True)) == [(0, 0, 0), (1, 1, 0), (2, 2, 0)]
    assert srbc_plan.select_eval(single, 0.0, 1.0, "cell", 1, 1, plain=True) == {}
    # quick protocol (1 rollout per cell): rates per pair over its k, then every evaluated k
    quick = [rec(0, 1, 20, 0, True), rec(0, 1, 40, 0, False), rec(0, 1, 60, 0, False),
             rec(0, 2, 20, 0, True), rec(3, 3, 20, 0, False), rec(3, 3, 40, 0, True)]
    assert srbc_plan.select_eval(quick, 0.2, 0.9, "cell", 1, 1) == {}
    got = srbc_plan.select_eval(quick, 0.2, 0.9, "pair", 1, 1)
    assert list(got) == [(0, 1, 20), (0, 1, 40), (0, 1, 60)] and got[(0, 1, 40)]["eval_rate"] == pytest.approx(1 / 3)


def test_select_from_eval_dir_and_cmi_files(tmp_path):
    ev = eval_dir(tmp_path / "ev", [rec(0, 1, 10, r, r < 5) for r in range(10)] +
                  [rec(2, 3, 10, r, True) for r in range(10)])
    tuples = [dict(source=0, target=1, step=10, episode_id=1, layout_seed=5, sim_id="s", env_id=0, cmi=0.3),
              dict(source=0, target=1, step=10, episode_id=2, layout_seed=6, sim_id="s", env_id=0, cmi=0.1),
              dict(source=4, target=5, step=30, episode_id=1, layout_seed=5, sim_id="s", env_id=0, cmi=0.2),
              dict(source=4, target=5, step=0, episode_id=1, layout_seed=5, sim_id="s", env_id=0, cmi=0.0)]
    low = tmp_path / "cmi" / "low_cmi.json"
    low.parent.mkdir()
    low.write_text(json.dumps({"format": "resteer-low-cmi", "format_version": 1,
                               "config": {"instructions": TASKS}, "tuples": tuples}))
    sel = srbc.select(srbc.Args(eval=str(ev), cmi=str(low.parent)))
    assert [(c["source"], c["target"], c["k"], c["pools"]) for c in sel["configs"]] == \
        [(0, 1, 10, ["eval", "cmi"]), (4, 5, 30, ["cmi"])]
    assert sel["configs"][0]["cmi_tuples"] == 2 and sel["configs"][0]["cmi_min"] == 0.1
    assert sel["per_pool"] == {"eval": 1, "cmi": 2} and set(sel["inputs"]) == {"eval_sha256", "cmi_sha256"}

    # cmi_states.jsonl: per source task, same-task cells dropped, the lowest half of the rest kept
    def state(src, step, per):
        return {"type": "state", "source": src, "step": step, "episode_id": 7, "layout_seed": 7, "sim_id": "s",
                "env_id": 0, "cmi": float(np.mean(per)), "cmi_normalized": 0.0, "cmi_per_instruction": per}
    per_a = [9.0] * 10
    per_a[2], per_a[3] = 0.1, 0.2          # source 0 at step 5: targets 2, 3 lowest; target 0 (own) is 0.0
    per_a[0] = 0.0
    per_b = [5.0 + t for t in range(10)]   # source 0 at step 10: all high
    lines = [{"type": "header", "format": "resteer-cmi-states", "config": {"instructions": TASKS}},
             state(0, 5, per_a), state(0, 10, per_b)]
    states = tmp_path / "cmi_states.jsonl"
    states.write_text("".join(json.dumps(x) + "\n" for x in lines))
    low2, instr, _ = srbc.load_cmi(str(states), 0.5)
    assert instr == TASKS and len(low2) == 9     # 18 cross-task cells, lowest 50 %
    assert all(t["target"] != 0 for t in low2)
    got = srbc_plan.select_cmi(low2, 1)
    assert (0, 2, 5) in got and (0, 3, 5) in got and (0, 9, 10) not in got
    with pytest.raises(UserError, match="resteer-low-cmi"):
        (tmp_path / "x.json").write_text('{"format": "other"}')
        srbc.load_cmi(str(tmp_path / "x.json"), 0.5)


def outcome_table(n_configs, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 0.6, n_configs)
    p[0], p[1] = 0.0, 1.0
    configs = [(c, c + 1, 10) for c in range(n_configs)]
    table = {(*c, r): bool(rng.random() < p[n]) for n, c in enumerate(configs) for r in range(100)}
    return configs, table


def run_schedule(configs, table, order_rng=None, **kw):
    """Drives the schedule like the collector, finishing a random part of each batch per call."""
    done, calls = {}, 0
    while True:
        missing, planned = srbc_plan.schedule(configs, done, **kw)
        if not missing:
            return done, planned, calls
        calls += 1
        if order_rng is not None:     # an interrupted, reordered run: only some of the batch finishes
            order_rng.shuffle(missing)
            missing = missing[:order_rng.randint(1, len(missing))]
        done.update({k: table[k] for k in missing})


def test_five_successes_fifty_attempts_rule():
    kw = dict(successes=5, attempts=50, batch=10)
    t = {(0, 1, 5, r): r in (3, 12, 13, 14, 15, 16, 17) for r in range(100)}   # 1 win in batch 0, 6 in batch 1
    t.update({(1, 2, 5, r): False for r in range(100)})                        # never succeeds
    t.update({(2, 3, 5, r): True for r in range(100)})                         # always
    cfg = [(0, 1, 5), (1, 2, 5), (2, 3, 5)]
    done, planned, calls = run_schedule(cfg, t, **kw)
    n = {c: sum(k[:3] == c for k in planned) for c in cfg}
    assert n == {(0, 1, 5): 20, (1, 2, 5): 50, (2, 3, 5): 10} and calls == 5
    assert srbc_plan.kept(cfg, planned, done, 5) == [(0, 1, 5, 3), (2, 3, 5, 0), (0, 1, 5, 12), (2, 3, 5, 1),
                                                (0, 1, 5, 13), (2, 3, 5, 2), (0, 1, 5, 14), (2, 3, 5, 3),
                                                (0, 1, 5, 15), (2, 3, 5, 4)]     # round-robin, smallest repeats
    # caps: total rollouts (spent batch by batch in configuration order) and kept episodes
    _, planned, _ = run_schedule(cfg, t, max_rollouts=25, **kw)
    assert len(planned) == 25 and [k[:3] for k in planned].count((2, 3, 5)) == 5
    done, planned, _ = run_schedule(cfg, t, max_episodes=4, **kw)
    assert len(planned) == 30, "batch 0 already gives 1 + 0 + 5 >= 4 keepable successes: no batch 1"
    assert srbc_plan.kept(cfg, planned, done, 5, max_episodes=4) == [(0, 1, 5, 3), (2, 3, 5, 0), (2, 3, 5, 1),
                                                               (2, 3, 5, 2)]


def test_capped_budget_spreads_over_configurations_in_repeat_order():
    kw = dict(successes=5, attempts=50, batch=10)
    configs = [(i, i + 1, 20) for i in range(10)]
    t = {(*c, r): r % 3 == 0 for c in configs for r in range(100)}
    _, planned, _ = run_schedule(configs, t, max_rollouts=45, **kw)          # config order: the last 5 get nothing
    assert sorted({k[0] for k in planned}) == [0, 1, 2, 3, 4]
    _, planned, _ = run_schedule(configs, t, max_rollouts=45, order="repeat", **kw)
    n = [sum(k[:3] == c for k in planned) for c in configs]
    assert len(planned) == 45 and n == [5] * 5 + [4] * 5, n                 # every configuration, repeats 0..3(4)
    assert all(sorted(k[3] for k in planned if k[:3] == c) == list(range(m)) for c, m in zip(configs, n))
    done, p1, _ = run_schedule(configs, t, **kw)                             # uncapped: order does not matter
    done2, p2, _ = run_schedule(configs, t, order="repeat", **kw)
    assert sorted(p1) == sorted(p2) and srbc_plan.kept(configs, p1, done, 5) == srbc_plan.kept(configs, p2, done2, 5)


def test_give_up_drops_configurations_without_a_success():
    t = {(0, 1, 5, r): r == 14 for r in range(100)}        # first success in batch 1
    t.update({(1, 2, 5, r): False for r in range(100)})    # never
    t.update({(2, 3, 5, r): r == 3 for r in range(100)})   # one success in batch 0
    cfg = [(0, 1, 5), (1, 2, 5), (2, 3, 5)]
    _, planned, _ = run_schedule(cfg, t, successes=5, attempts=50, batch=10, give_up=10)
    n = {c: sum(k[:3] == c for k in planned) for c in cfg}
    assert n == {(0, 1, 5): 10, (1, 2, 5): 10, (2, 3, 5): 50}, n
    _, planned, _ = run_schedule(cfg, t, successes=5, attempts=50, batch=10, give_up=20)
    n = {c: sum(k[:3] == c for k in planned) for c in cfg}
    assert n == {(0, 1, 5): 50, (1, 2, 5): 20, (2, 3, 5): 50}, n


def test_kept_set_does_not_depend_on_scheduling():
    configs, table = outcome_table(30)
    kw = dict(successes=5, attempts=50, batch=10)
    done, planned, _ = run_schedule(configs, table, **kw)
    ref = srbc_plan.kept(configs, planned, done, 5)
    for c in configs:
        tried = sorted(k[3] for k in planned if k[:3] == c)
        wins = [r for r in tried if table[(*c, r)]]
        assert tried == list(range(len(tried))) and len(tried) % 10 == 0 and len(tried) <= 50
        assert len(tried) == 50 or len(wins) >= 5                  # stop only with 5 successes
        assert sum(table[(*c, r)] for r in tried[:-10]) < 5        # ... not earlier than needed
        assert [k[3] for k in ref if k[:3] == c] == wins[:5]
    for s in range(5):
        d2, p2, calls = run_schedule(configs, table, order_rng=random.Random(s), **kw)
        assert calls > 5 and sorted(p2) == sorted(planned) and srbc_plan.kept(configs, p2, d2, 5) == ref


def episodes_fixture():
    eps, n = [], 0
    for (i, j), count, pools in [((0, 1), 70, ["eval"]), ((0, 2), 10, ["eval"]), ((0, 3), 10, ["eval", "cmi"]),
                                 ((0, 4), 10, ["eval"]), ((5, 6), 25, ["cmi"]), ((5, 7), 15, ["cmi"])]:
        for r in range(count):
            eps.append({"round": 0, "source": i, "target": j, "k": 10 + r % 2, "repeat": r, "pools": pools,
                        "log": f"l{n}"})
            n += 1
    return eps


def test_mix_sizes_ratios_and_determinism():
    eps = episodes_fixture()
    count = lambda ch, key: {k: sum(1 for e in ch if key(e) == k) for k in {key(e) for e in ch}}  # noqa: E731
    for method in ("random", "stratified", "balanced"):
        a, rep = srbc_plan.mix(eps, {"eval": 1, "cmi": 1}, 60, method, "pair", [1, 0])
        b, _ = srbc_plan.mix(list(reversed(eps)), {"eval": 1, "cmi": 1}, 60, method, "pair", [1, 0])
        assert a == b and len(a) == 60 and len({e["log"] for e in a}) == 60
        assert rep["eval"] == {"available": 100, "quota": 30, "drawn": 30} and rep["fill"] == 0
        assert sum(e["drawn_for"] == "cmi" for e in a) == 30
    st, _ = srbc_plan.mix(eps, {"eval": 1, "cmi": 1}, 60, "stratified", "pair", 0)
    evals = count([e for e in st if e["drawn_for"] == "eval"], lambda e: e["target"])
    assert evals == {1: 21, 2: 3, 3: 3, 4: 3}        # proportional to 70/10/10/10
    ba, _ = srbc_plan.mix(eps, {"eval": 1, "cmi": 1}, 60, "balanced", "pair", 0)
    evals = count([e for e in ba if e["drawn_for"] == "eval"], lambda e: e["target"])
    assert sorted(evals.values()) == [7, 7, 8, 8]
    cmis = count([e for e in ba if e["drawn_for"] == "cmi"], lambda e: e["target"])
    # pair (0, 3) is in both pools: what eval left of it (2 or 3) goes to cmi, the other strata share the rest
    assert cmis[3] == 10 - evals[3] and cmis[6] + cmis[7] == 30 - cmis[3] and abs(cmis[6] - cmis[7]) <= 1
    # a 3:1 ratio; a pool too small for its share is filled from the rest; more than exists -> all
    r3, rep = srbc_plan.mix(eps, {"eval": 3, "cmi": 1}, 40, "random", "pair", 0)
    assert rep["eval"]["drawn"] == 30 and rep["cmi"]["drawn"] == 10
    only_eval = [dict(e, pools=["eval"]) for e in eps[:20]] + [dict(e, pools=["cmi"]) for e in eps[100:105]]
    got, rep = srbc_plan.mix(only_eval, {"eval": 1, "cmi": 1}, 20, "balanced", "pair", 0)
    assert len(got) == 20 and rep["cmi"]["drawn"] == 5 and rep["eval"]["drawn"] == 10 and rep["fill"] == 5
    assert len(srbc_plan.mix(eps, {"eval": 1, "cmi": 1}, 10 ** 4, "random", "pair", 0)[0]) == len(eps)
    assert srbc_plan.mix(eps, {"eval": 1, "cmi": 1}, 60, "random", "pair", 1)[0] != \
        srbc_plan.mix(eps, {"eval": 1, "cmi": 1}, 60, "random", "pair", 2)[0]


def expert(url):
    return subprocess.Popen([sys.executable, str(ROOT / "tools" / "expert.py"), "--lcm-url", url],
                            stderr=subprocess.DEVNULL)


def test_recorded_switch_is_labelled_source_then_target(tmp_path):
    """A real switched rollout (expert as the policy process), recorded by the evaluator and labelled."""
    url, key = bus_url(), (3, 9, 6, 0)      # put the bowl on the plate, switch to turn on the stove at 6
    cells = tmp_path / "cells.json"
    cells.write_text(json.dumps([list(key)]))
    args = evaluate.Args(out=str(tmp_path / "ev"), lcm_url=url, cells=str(cells), record=str(tmp_path / "logs"),
                         step_limit=120, discover_s=1.0)
    log = tmp_path / "logs" / evaluate.record_name(key)
    with sim_daemon(url, "--envs", 1):
        pol = expert(url)
        try:
            assert evaluate.main(args) == 0
            r = json.loads((tmp_path / "ev" / "rollouts.jsonl").read_text())
            assert r["success"] and r["success_step"] > 6 and r["steps"] > 30
            ep = {"round": 0, "source": 3, "target": 9, "k": 6, "repeat": 0, "log": str(log)}
            info = srbc.build_dataset([ep], tmp_path / "a.rsd.zst", {"test": 1})
            log.unlink()                       # a missing log: that rollout is run again, identically
            assert evaluate.main(args) == 0
            assert len((tmp_path / "ev" / "rollouts.jsonl").read_text().splitlines()) == 2
            info2 = srbc.build_dataset([ep], tmp_path / "b.rsd.zst", {"test": 1})
            assert (info2["episodes"], info2["frames"]) == (info["episodes"], info["frames"]) == (1, r["steps"])
        finally:
            pol.kill()
            pol.wait()
    assert len(log.read_bytes()) > 1000
    chans = [e.channel for e in lcmlog.read(str(log))]
    assert chans[0] == "RESTEER_SIM_INFO" and chans[1] == "RESTEER_EVENT" and chans[-1] == "RESTEER_EVENT"
    assert chans.count("RESTEER_INSTRUCTION") == 1 and chans.count("RESTEER_ACTION") >= r["steps"]
    a, meta = dataset.load(str(tmp_path / "a.rsd.zst"))
    b, meta_b = dataset.load(str(tmp_path / "b.rsd.zst"))   # the re-run: the same frames, bit for bit
    assert sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a)
    assert meta["srbc"] == {"test": 1} and meta["task_instructions"] == TASKS
    assert list(a["step"]) == list(range(r["steps"]))
    assert (a["task_id"][:6] == 3).all() and (a["task_id"][6:] == 9).all()
    assert (a["source"] == log_to_dataset.SOURCES.index("srbc")).all() and a["episode_success"].all()
    with pytest.raises(UserError, match="do not switch"):   # the check fails for a wrong k
        srbc.build_dataset([dict(ep, k=7)], tmp_path / "c.rsd.zst", {})
    d = srbc.build_dataset([ep], tmp_path / "d.rsd.zst", {}, prefix="drop")   # only [k, T)
    c, _ = dataset.load(str(tmp_path / "d.rsd.zst"))
    assert d["frames"] == r["steps"] - 6 and list(c["step"]) == list(range(6, r["steps"]))
    assert (c["task_id"] == 9).all() and np.array_equal(c["action"], a["action"][6:])


def tiny_init(tmp_path, url) -> str:
    """A tiny policy trained for a few steps on one recorded expert rollout (k = 0)."""
    ev = evaluate.connect(evaluate.Args(lcm_url=url, step_limit=150, record=str(tmp_path / "demo_logs"),
                                        discover_s=1.0), tmp_path / "demo")
    assert evaluate.run_rollouts(ev, [(9, 9, 0, 0)])[0]["success"]
    arrays, meta = log_to_dataset.convert(log_to_dataset.Args(inputs=[str(tmp_path / "demo_logs")]))
    dataset.save(str(tmp_path / "demo.rsd.zst"), arrays, meta)
    assert train_bc.main(train_bc.Args(data=str(tmp_path / "demo.rsd.zst"), out=str(tmp_path / "init"), steps=3,
                                       batch=8, hidden=16, layers=1, warmup=1, progress=False)) == 0
    return str(tmp_path / "init" / "policy")


def test_tiny_end_to_end_rounds_resume_identically(tmp_path, capsys):
    url = bus_url()
    ev = eval_dir(tmp_path / "ev", [rec(0, 9, 5, r, r < 1) for r in range(2)] +      # 0.5: selected
                  [rec(5, 9, 10, r, r < 1) for r in range(2)] + [rec(2, 9, 5, 0, True)])  # 1.0: not
    low = tmp_path / "low_cmi.json"
    low.write_text(json.dumps({"format": "resteer-low-cmi", "config": {"instructions": TASKS}, "tuples": [
        dict(source=0, target=9, step=5, cmi=0.1), dict(source=7, target=9, step=5, cmi=0.2)]}))
    with sim_daemon(url, "--envs", 2):
        pol = expert(url)
        try:
            init = tiny_init(tmp_path, url)
        finally:
            pol.kill()
            pol.wait()
        args = srbc.Args(out=str(tmp_path / "srbc"), eval=str(ev), cmi=str(low), init=init, successes=2, batch=2,
                         attempts=4, total=4, mix="balanced", lcm_url=url, discover_s=1.0, step_limit=150,
                         policy=f"{sys.executable} tools/expert.py --lcm-url {{lcm_url}}", rounds=2,
                         train_data=str(tmp_path / "demo.rsd.zst") + ":1", train_steps=2, train_batch=8)
        capsys.readouterr()
        res = srbc.main(args)
        assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == res
        files = {p: p.read_bytes() for p in (tmp_path / "srbc").rglob("*") if p.is_file() and "logs" not in p.parts}
        res2 = srbc.main(args)                 # everything done: nothing re-run, identical outputs
    assert res2 == res and {p: p.read_bytes() for p in files} == files
    out = tmp_path / "srbc"
    sel = json.loads((out / "selection.json").read_text())
    assert [(c["source"], c["target"], c["k"], c["pools"]) for c in sel["configs"]] == \
        [(0, 9, 5, ["eval", "cmi"]), (5, 9, 10, ["eval"]), (7, 9, 5, ["cmi"])]
    col = json.loads((out / "round-00" / "collect.json").read_text())
    assert col["rollouts"] == 6 and col["kept"] == 6, "the expert always succeeds: 2 of 2 per configuration"
    mix1 = json.loads((out / "round-01" / "mix.json").read_text())
    assert len(mix1["episodes"]) == 4 and {e["round"] for e in mix1["episodes"]} <= {0, 1}
    assert mix1["pools"]["eval"]["available"] == 8, "round 1 mixes both rounds' episodes (accumulate)"
    a, meta = dataset.load(str(out / "round-01" / "srbc.rsd.zst"))
    assert len(a["episode_id"]) == 4 and meta["srbc"]["round"] == 1
    r0, r1 = res["rounds"]
    assert r0["collected_with"] == init and r1["collected_with"] == r0["checkpoint"] == r1["init"]
    assert res["checkpoint"] == r1["checkpoint"] and Path(res["checkpoint"], "weights.npz").exists()
    cfg = json.loads(Path(res["checkpoint"], "config.json").read_text())
    assert cfg["info"]["init"]["path"] == r0["checkpoint"]
    assert [d["weight"] for d in cfg["info"]["datasets"]] == [1.0, 15.0]
    with pytest.raises(UserError, match="another configuration"):
        srbc.main(srbc.Args(**{**args.__dict__, "total": 3}))


def test_an_indexed_evaluation_directory_selects_like_the_plain_one(tmp_path):
    import zstandard
    recs = [{"source": i, "target": j, "k": k, "repeat": 0, "success": (i + j + k) % 3 == 0}
            for i in range(3) for j in range(3) for k in (0, 20, 40)]
    data = b"".join(json.dumps(r).encode() + b"\n" for r in recs)
    summary = json.dumps({"task_instructions": ["a", "b", "c"]})
    plain, packed = tmp_path / "plain", tmp_path / "packed"
    for d in (plain, packed):
        d.mkdir()
        (d / "summary.json").write_text(summary)
    (plain / "rollouts.jsonl").write_bytes(data)
    (packed / "rollouts.jsonl.zst").write_bytes(zstandard.ZstdCompressor().compress(data))
    assert srbc.load_eval(str(packed)) == srbc.load_eval(str(plain))    # records, tasks and the plain file's digest
    packed_bytes = (packed / "rollouts.jsonl.zst").read_bytes()
    for bad in (b"\x28\xb5\x2f\xfd garbage", packed_bytes[:len(packed_bytes) // 2]):   # garbage, cut off
        (packed / "rollouts.jsonl.zst").write_bytes(bad)
        with pytest.raises(UserError, match="not an evaluation directory"):
            srbc.load_eval(str(packed))


def test_collect_noise_reaches_the_served_policy_and_the_configuration(tmp_path, monkeypatch):
    ck = str(ROOT / "ckpt" / "base" / "policy")
    started = []
    monkeypatch.setattr(srbc.subprocess, "Popen", lambda cmd, **kw: started.append(cmd) or "proc")
    monkeypatch.setattr(srbc.compare_policies, "wait_policy", lambda proc, log, timeout: None)
    for noise in (0.5, 1.0):
        srbc.start_policy(srbc.Args(init=ck, collect_noise=noise), ck, tmp_path / "policy.log")
        assert started[-1][started[-1].index("--noise-scale") + 1] == repr(noise)
    base = dict(init=ck, eval=str(eval_dir(tmp_path / "ev", [rec(0, 9, 5, 0, True)])))
    for policy in ("bus", "{python} tools/serve_policy.py --checkpoint {checkpoint}"):
        with pytest.raises(UserError, match="--collect-noise"):
            srbc.Args(**base, policy=policy, collect_noise=1.0).check()
    with pytest.raises(UserError, match="--collect-noise"):
        srbc.Args(**base, collect_noise=-1.0).check()
    # the evaluated 0.5 stays out of config.json (earlier runs resume unchanged); any other value is in it
    for noise, written in ((0.5, False), (1.0, True)):
        out = tmp_path / f"srbc{noise}"
        srbc.main(srbc.Args(**base, out=str(out), collect_noise=noise, band="0:1", stop_after="select"))
        assert ("collect_noise" in json.loads((out / "config.json").read_text())) == written
