"""Layout seeds (tools/seeds.py): every purpose's seeds are disjoint from every other's for
realistic and maximal settings, the demo seeds are today's (the committed datasets stay valid),
the evaluator takes its seeds from the module, and single-task success is the diagonal."""
import json
from pathlib import Path

import pytest
from conftest import ROOT

import evaluate
import resteer_loop
import seeds
import steer_scores
from cli import UserError

from resteer import sim_command_t

TASKS = 10
K_FULL = range(0, 100, 5)          # the full protocol's switch steps
K_MAX = range(0, seeds.MAX_K, 5)   # k up to 995


def demo_seeds(seed_bases, per_task=seeds.MAX_DEMOS_PER_TASK):
    return {seeds.demo(b, t, k) for b in seed_bases for t in range(TASKS) for k in range(per_task)}


def rollout_seeds(purpose, run_seeds, ks, repeats):
    return {seeds.rollout(purpose, s, i, j, k, r) for s in run_seeds for i in range(TASKS) for j in range(TASKS)
            for k in ks for r in (range(repeats) if isinstance(repeats, int) else repeats)}


def test_demo_seeds_are_todays_and_stay_in_their_namespace():
    assert seeds.demo(0, 0, 0) == 0 and seeds.demo(0, 3, 17) == 3017 and seeds.demo(500, 9, 999) == 9999 + 500
    assert seeds.demo(seeds.MAX_SEED_BASE, 99, 999) == seeds.SPAN - 1
    for bad in [(-1, 0, 0), (seeds.MAX_SEED_BASE + 1, 0, 0), (0, 100, 0), (0, 0, 1000), (0, 0, -1), (0.0, 0, 0)]:
        with pytest.raises(ValueError):
            seeds.demo(*bad)
    manifest = json.loads((ROOT / "data" / "demos" / "manifest.json").read_text())   # the committed demos
    b, per_task = manifest["config"]["seed_base"], manifest["config"]["per_task"]
    assert set(manifest["episodes"]) <= {str(s) for s in demo_seeds([b], per_task)}


def test_rollout_seeds_bounds():
    assert seeds.rollout("eval", 0, 0, 0, 0, 0) == 1 << 48
    assert seeds.rollout("srbc", 1, 3, 7, 40, 0) == (2 << 48) + 1_030_704_000
    top = seeds.rollout("srbc", seeds.MAX_ROLLOUT_SEED, 99, 99, 999, 99)
    assert seeds.purpose_of(top) == "srbc" and top < 3 << 48
    for bad in [("demo", 0, 0, 0, 0, 0), ("eval", -1, 0, 0, 0, 0), ("eval", seeds.MAX_ROLLOUT_SEED + 1, 0, 0, 0, 0),
                ("eval", 0, 100, 0, 0, 0), ("eval", 0, 0, 100, 0, 0), ("eval", 0, 0, 0, 1000, 0),
                ("eval", 0, 0, 0, 0, 100), ("eval", 0, 0, 0, 0, True)]:
        with pytest.raises(ValueError):
            seeds.rollout(*bad)
    # int64 end to end: the largest seed and its episode ids survive JSON and the LCM message
    for s in (top, top * 16 + 15):
        assert json.loads(json.dumps({"seed": s}))["seed"] == s
        c = sim_command_t()
        c.layout_seed = c.episode_id = s
        d = sim_command_t.decode(c.encode())
        assert (d.layout_seed, d.episode_id) == (s, s)
    assert seeds.purpose_of(-1) == "" and seeds.purpose_of(3 << 48) == ""


def test_purposes_are_pairwise_disjoint():
    demos = demo_seeds([0, 50, 100, 1000, 10**6, seeds.MAX_SEED_BASE])   # incl. --extra-demos seed bases
    evals = rollout_seeds("eval", range(100), K_FULL, 10)                   # full grid, seeds 0..99
    edge_r = (0, 1, seeds.MAX_REPEATS - 2, seeds.MAX_REPEATS - 1)             # k up to 995, repeats up to 100
    evals_max = rollout_seeds("eval", [0, 1, 99, seeds.MAX_ROLLOUT_SEED], K_MAX, edge_r)
    srbc = rollout_seeds("srbc", range(1, 6), K_FULL, seeds.MAX_REPEATS)    # --seed 1, rounds 0..4, attempts 100
    srbc_max = rollout_seeds("srbc", [0, 1, 99, seeds.MAX_ROLLOUT_SEED], K_MAX, edge_r)
    assert len(evals) == 100 * TASKS * TASKS * len(K_FULL) * 10      # injective within a purpose
    assert len(evals_max) == 4 * TASKS * TASKS * len(K_MAX) * len(edge_r)
    by_purpose = {"demo": demos, "eval": evals | evals_max, "srbc": srbc | srbc_max}
    names = list(by_purpose)
    for a in range(len(names)):
        assert {seeds.purpose_of(s) for s in by_purpose[names[a]]} == {names[a]}
        for b in range(a + 1, len(names)):
            assert not by_purpose[names[a]] & by_purpose[names[b]], (names[a], names[b])


class FakeBus:
    def __init__(self):
        self.sent = []

    def publish(self, channel, msg):
        self.sent.append((channel, msg))


@pytest.mark.parametrize("purpose", seeds.ROLLOUT_PURPOSES)
def test_the_evaluator_takes_its_seeds_from_the_module(tmp_path, purpose):
    assert not hasattr(evaluate, "layout_seed"), "no second formula"
    bus = FakeBus()
    ev = evaluate.Evaluator(evaluate.Args(out=str(tmp_path), seed=3, layout_purpose=purpose), bus, [], tmp_path, 0)
    ev.tasks = [f"task {t}" for t in range(TASKS)]
    for n, key in enumerate([(1, 1, 0, 49), (3, 7, 40, 0), (9, 0, 95, 9)]):
        ev.start("s", n, key)
        c = next(m for ch, m in bus.sent if isinstance(m, sim_command_t) and m.env_id == n)
        assert c.layout_seed == seeds.rollout(purpose, 3, *key) and seeds.purpose_of(c.layout_seed) == purpose
        assert c.episode_id // 16 == c.layout_seed
    ev.records_f.close()


def test_single_task_evaluation_never_runs_a_demo_layout():
    """The issue: `--single-task 50` ran task t's rollouts on the middle-drawer demos' layouts."""
    args = evaluate.Args(single_task=50)
    keys, _ = evaluate.grid(args, TASKS)
    ev = {seeds.rollout(args.layout_purpose, args.seed, *k) for k in keys}
    manifest = json.loads((ROOT / "data" / "demos" / "manifest.json").read_text())
    assert not ev & {int(s) for s in manifest["episodes"]}
    assert not ev & demo_seeds([0])


def test_resume_with_other_layouts_is_refused(tmp_path):
    args = evaluate.Args(out=str(tmp_path), seed=0)
    key = (3, 7, 40, 0)
    good = {key: {"seed": seeds.rollout("eval", 0, *key)}}
    evaluate.check_seeds(args, good, tmp_path)
    for rec in ({"seed": 30704000}, {"seed": seeds.rollout("srbc", 0, *key)}, {"seed": seeds.rollout("eval", 1, *key)}):
        with pytest.raises(UserError, match="would mix layouts"):   # an old record, another purpose, another seed
            evaluate.check_seeds(args, {key: rec}, tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"format_version": 1, "steps": "0:100:5", "seed": 0}))
    with pytest.raises(UserError, match="format 1"):
        evaluate.resume_config(tmp_path, {"format_version": evaluate.FORMAT_VERSION, "seed": 0})
    new = tmp_path / "new"
    new.mkdir()
    config = {"format_version": evaluate.FORMAT_VERSION, "seed": 0, "layout_purpose": "eval"}
    evaluate.resume_config(new, config)
    evaluate.resume_config(new, config)   # the same evaluation resumes
    with pytest.raises(UserError, match="other settings"):
        evaluate.resume_config(new, {**config, "layout_purpose": "srbc"})


def test_single_task_success_is_the_diagonal_at_k0():
    names = ["a", "b", "c"]
    recs = []
    for j in range(3):   # the diagonal: a 1/2, b 1/2, c 0/2 at k = 0; every off-diagonal k = 0 cell succeeds
        recs += [dict(source=j, target=j, k=0, success=(r == 0 and j < 2)) for r in range(2)]
        recs += [dict(source=i, target=j, k=0, success=True) for i in range(3) if i != j]
        recs += [dict(source=j, target=j, k=5, success=True)]
    s = steer_scores.summarize(recs, names, [0, 5], {})
    assert [s["per_task"][n]["single_task_success"] for n in names] == [0.5, 0.5, 0.0]
    assert s["single_task_success"] == pytest.approx(1 / 3)
    single = steer_scores.summarize([r for r in recs if r["source"] == r["target"] and r["k"] == 0], names, [0], {})
    assert single["single_task_success"] == pytest.approx(1 / 3)   # --single-task: the same number


def test_loop_report_labels_the_diagonal():
    src = Path(resteer_loop.__file__).read_text()
    assert "single-task (k = 0 cells)" not in src and "single-task (j = i, k = 0)" in src
