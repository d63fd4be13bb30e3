"""Steerability evaluator: score arithmetic, resume equivalence, and losing a sim
or the policy process mid-run without losing or changing any result."""
import json
import math
import subprocess
import sys
import threading
import time

import pytest
from conftest import ROOT, bus_url, sim_daemon

import evaluate
import procs
import steer_scores

NAMES = ["a", "b", "c"]


def test_score_arithmetic_on_hand_made_records():
    recs = []
    # source 0: to b succeeds at k=0 always, at k=5 half the time; to c never; to a (same task) always
    for r in range(2):
        recs += [dict(source=0, target=1, k=0, success=True), dict(source=0, target=1, k=5, success=r == 0),
                 dict(source=0, target=2, k=0, success=False), dict(source=0, target=2, k=5, success=False),
                 dict(source=0, target=0, k=0, success=True), dict(source=0, target=0, k=5, success=True)]
    s = steer_scores.summarize(recs, NAMES, [0, 5], {})
    assert s["steerability_score"] == pytest.approx((1 + 0.5 + 0 + 0) / 4)
    assert s["score_incl_same_task"] == pytest.approx((1 + 0.5 + 0 + 0 + 1 + 1) / 6)
    assert s["score_by_switch_step"] == {"0": pytest.approx(0.5), "5": pytest.approx(0.25)}
    t = s["per_task"]["a"]
    assert t["score"] == pytest.approx(0.375) and t["single_task_success"] == 1.0
    assert t["success_rate"]["b"] == {"0": 1.0, "5": 0.5} and t["success_rate"]["a"]["5"] == 1.0
    assert "b" not in s["per_task"], "sources without rollouts are not reported"
    assert s["num_rollouts"] == 12 and s["num_cells"] == 6
    assert s["steerability_score_se"] == pytest.approx(
        (sum((x - 0.375) ** 2 for x in (1, .5, 0, 0)) / 3) ** .5 / 2)
    assert math.isnan(steer_scores.summarize([], NAMES, [0], {})["steerability_score"])


def test_compare_labels_columns_and_prints_differences(tmp_path, capsys):
    one = [dict(source=0, target=1, k=0, success=True), dict(source=0, target=2, k=0, success=False)]
    two = [dict(source=0, target=1, k=0, success=True), dict(source=0, target=2, k=0, success=True)]
    for name, recs in (("x", one), ("y", two)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text(json.dumps(steer_scores.summarize(recs, NAMES, [0], {})))
    assert steer_scores.main(steer_scores.Args([f"base={tmp_path}/x/summary.json", f"{tmp_path}/y/summary.json"])) == 0
    head, _, row = capsys.readouterr().out.splitlines()[:3]
    assert head == "| metric | base | y | Δ y |"                      # a label, else the directory name
    assert row.startswith("| steerability (j != i) | 0.500") and row.endswith("| +0.500 ± 0.500 |")   # paired over 2 cells: diffs 0, 1
    assert steer_scores.main(steer_scores.Args([f"{tmp_path}/y/summary.json"])) == 0
    head, sep, row = capsys.readouterr().out.splitlines()[:3]     # one summary: no difference columns
    assert (head, sep) == ("| metric | y |", "|---|---|") and row.endswith("| 1.000 ± 0.000 |")


GRID = dict(sources="3,9", targets="3,9", switch_steps="0:30:10", repeats=1, discover_s=1.5, sim_timeout_s=2.0,
            stall_timeout_s=20.0)


def run_eval(url, out, **kw):
    args = evaluate.Args(out=str(out), lcm_url=url, **{**GRID, **kw})
    assert evaluate.main(args) == 0
    s = json.loads((out / "summary.json").read_text())
    return s


def policy(url, *extra):
    """The bundled base policy: stateless, its noise seeded per (layout, step, instruction), so a
    restarted process continues every rollout exactly as before."""
    return procs.start_policy(url, ROOT / "ckpt" / "base" / "policy", extra=extra, stderr=subprocess.DEVNULL)


def wait_records(path, n, timeout_s=60):
    t_end = time.time() + timeout_s
    while time.time() < t_end:
        if path.exists() and len(path.read_text().splitlines()) >= n:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path}: fewer than {n} records")


def test_resume_and_failures_give_the_uninterrupted_summary(tmp_path):
    url = bus_url()
    with sim_daemon(url, "--envs", 2, sim_id="s1"), sim_daemon(url, "--envs", 2, sim_id="s2") as s2:
        pol = policy(url)
        try:
            reference = run_eval(url, tmp_path / "ref")
            assert reference["num_rollouts"] == 12

            # interrupted run (the evaluator dies mid-run, torn last line), then the same command again
            out = tmp_path / "resumed"
            p = subprocess.Popen([sys.executable, str(ROOT / "tools" / "evaluate.py"), "--out", str(out),
                                  "--lcm-url", url] + [f"--{k.replace('_', '-')}={v}" for k, v in GRID.items()],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            wait_records(out / "rollouts.jsonl", 4)
            p.kill()
            p.wait()
            with open(out / "rollouts.jsonl", "a") as f:
                f.write('{"source": 3, "tar')
            assert run_eval(url, out) == reference

            # a sim killed and the policy process restarted mid-run: nothing lost, nothing changed
            out = tmp_path / "failures"
            result = {}
            t = threading.Thread(target=lambda: result.setdefault("s", run_eval(url, out)))
            t.start()
            wait_records(out / "rollouts.jsonl", 3)
            s2.proc.kill()
            pol.kill()
            pol.wait()
            time.sleep(1.5)
            pol = policy(url, "--gather-ms", "30")   # batching observations changes no result
            t.join(120)
            assert result.get("s") == reference
        finally:
            pol.kill()
            pol.wait()
