"""tools/seed_report.py: results over training seeds (mean ± SE over seeds, paired differences over seeds
and over cells, single-task, [oracle], refusals, JSON) on synthetic 3-task summaries with k in {0, 20};
and results_index's "Over training seeds" table for a group of entries."""
import json
import math
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

import results_index
import seed_report
import steer_scores
from cli import UserError

TASKS, STEPS, REPEATS = ["a", "b", "c"], [0, 20], 4


def records(cross: float, special: dict | None = None, same: dict | None = None, steps=STEPS) -> list[dict]:
    """REPEATS rollouts per cell: j != i cells succeed at rate `cross` (special {(i, j, k): rate} overrides),
    j = i cells at `same` {i: rate} (default 1.0)."""
    out = []
    for i in range(3):
        for j in range(3):
            for k in steps:
                rate = (same or {}).get(i, 1.0) if i == j else (special or {}).get((i, j, k), cross)
                if steps == [0] and i != j:
                    continue
                n = round(rate * REPEATS)
                out += [{"source": i, "target": j, "k": k, "success": m < n} for m in range(REPEATS)]
    return out


def checkpoint(tmp_path, name: str, oracle: str = "") -> str:
    d = tmp_path / "ckpt" / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.json").write_text(json.dumps({"info": {"oracle": oracle} if oracle else {}}))
    return str(d)


def write(tmp_path, name: str, recs: list[dict], ckpt: str, sha: str, *, eval_seed=0, protocol="quick",
          steps=STEPS, provenance=True, per_task=4) -> str:
    s = steer_scores.summarize(recs, TASKS, steps, {"switch_steps": steps, "repeats": REPEATS, "seed": eval_seed,
                                                    "layout_purpose": "eval",
                                                    "single_task": 0 if steps != [0] else per_task})
    if provenance:
        s["provenance"] = {"policy": {"checkpoint": ckpt, "weights_sha256": sha, "noise_scale": 0.5},
                           "seed": eval_seed, "protocol": protocol, "format_version": 1}
    d = tmp_path / "runs" / name
    d.mkdir(parents=True)
    (d / "summary.json").write_text(json.dumps(s))
    (d / "rollouts.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    return str(d / "summary.json")


@pytest.fixture
def grid(tmp_path):
    """Reference A: j != i rates 0.25, 0.5, 0.25 per seed, task c's k = 0 success 0.5 in seed 0;
    B [oracle]: 0.5 (cell (a, b, 20): 1.0), 0.75, 0.5."""
    ca, cb = checkpoint(tmp_path, "A"), checkpoint(tmp_path, "B", oracle="simulator state")
    a = [write(tmp_path, f"A{s}", records(r, same={2: 0.5} if s == 0 else None), ca, f"a{s}" * 32)
         for s, r in enumerate([0.25, 0.5, 0.25])]
    b = [write(tmp_path, "B0", records(0.5, {(0, 1, 20): 1.0}), cb, "b0" * 32),
         write(tmp_path, "B1", records(0.75), cb, "b1" * 32),
         write(tmp_path, "B2", records(0.5), cb, "b2" * 32)]
    return tmp_path, a, b


def se(x) -> float:
    return float(np.std(x, ddof=1) / math.sqrt(len(x)))


def run(groups, single="", out=""):
    return seed_report.main(seed_report.Args(tuple(groups), single, out))


def test_numbers_over_seeds_and_cells_and_the_json(grid, capsys):
    tmp, a, b = grid
    out = tmp / "seeds.json"
    assert run(["A=" + ",".join(a), "B=" + ",".join(b)], out=str(out)) == 0
    text = capsys.readouterr().out
    rep = json.loads(out.read_text())
    assert rep["format"] == "resteer-seed-report" and rep["format_version"] == 1 and rep["reference"] == "A"
    assert rep["args"]["groups"] == ["A=" + ",".join(a), "B=" + ",".join(b)] and rep["protocol"]["eval seed"] == 0
    ma, mb = rep["methods"]
    assert ma["seeds"] == mb["seeds"] == 3 and ma["delta"] is None
    assert ma["steerability"]["per_seed"] == [0.25, 0.5, 0.25]
    assert ma["steerability"]["mean"] == pytest.approx(1 / 3) and ma["steerability"]["se"] == pytest.approx(1 / 12)
    b_seeds = [(11 * 0.5 + 1.0) / 12, 0.75, 0.5]
    assert mb["steerability"]["per_seed"] == pytest.approx(b_seeds)
    assert mb["steerability"]["mean"] == pytest.approx(np.mean(b_seeds))
    assert mb["steerability"]["se"] == pytest.approx(se(b_seeds))
    d = [x - y for x, y in zip(b_seeds, [0.25, 0.5, 0.25])]            # over seeds: 0.2917, 0.25, 0.25
    assert mb["delta"]["over_seeds"]["mean"] == pytest.approx(np.mean(d))
    assert mb["delta"]["over_seeds"]["se"] == pytest.approx(se(d))
    cells = [0.75 - 1 / 3] + [(0.5 + 0.75 + 0.5) / 3 - 1 / 3] * 11    # over cells: means over seeds, then B - A
    ci = mb["delta"]["over_cells"].pop("ci95")
    assert mb["delta"]["over_cells"] == {"mean": pytest.approx(np.mean(cells)), "se": pytest.approx(se(cells)),
                                         "cells": 12}
    assert ci == [pytest.approx(np.mean(cells) - 2.201 * se(cells)), pytest.approx(np.mean(cells) + 2.201 * se(cells))]
    assert mb["delta"]["over_seeds"]["ci95"] == [pytest.approx(np.mean(d) - 4.303 * se(d)),
                                                 pytest.approx(np.mean(d) + 4.303 * se(d))]   # 3 seeds: t(0.975, 2)
    # single-task from the grid's j = i, k = 0 cells: A's task c is 0.5 in seed 0
    assert ma["single_task"]["per_seed"] == pytest.approx([2.5 / 3, 1, 1])
    assert ma["single_task"]["weakest"] == {"task": "c", "mean": pytest.approx(2.5 / 3)}
    assert mb["single_task"]["mean"] == 1.0 and ma["single_task_from"] == "grid"
    assert (ma["oracle"], mb["oracle"], mb["oracle_agrees"]) == ("", "simulator state", True)
    rows = text.splitlines()
    assert rows[2].startswith("| A | 3 | 0.333 ± 0.083 | 0.250, 0.500, 0.250 | — | — | 0.944 ± 0.056 | c (0.833) |")
    assert rows[3].startswith(f"| B [oracle] | 3 | {np.mean(b_seeds):.3f} ± {se(b_seeds):.3f} |")
    assert f"+{np.mean(d):.3f} ± {se(d):.3f} | +{np.mean(cells):.3f} ± {se(cells):.3f} (12 cells)" in rows[3]
    assert "[oracle]: training data made from simulator state" in text and "fewer than 3" not in text
    assert not list(tmp.glob("seeds.json.*"))     # written atomically, no temp file left


def test_single_task_summaries_and_oracle_disagreement(grid, capsys):
    tmp, a, b = grid
    ca, cx = checkpoint(tmp, "A"), checkpoint(tmp, "X", oracle="scripted expert after the switch")
    sa = [write(tmp, f"sA{s}", records(0, same={1: 0.75}, steps=[0]), ca, f"a{s}" * 32, protocol="single_task",
                steps=[0]) for s in range(3)]
    sb = [write(tmp, f"sB{s}", records(0, same={0: 0.5 if s else 0.25}, steps=[0]), ca, f"b{s}" * 32,
                protocol="single_task", steps=[0]) for s in range(3)]
    b2 = b[:2] + [write(tmp, "B2x", records(0.5), cx, "b2" * 32)]
    out = tmp / "s.json"
    run(["A=" + ",".join(a), "B=" + ",".join(b2)], single=f"A={','.join(sa)}; B={','.join(sb)}", out=str(out))
    text = capsys.readouterr().out
    ma, mb = json.loads(out.read_text())["methods"]
    assert ma["single_task_from"] == "single" and ma["single_task"]["mean"] == pytest.approx(2.75 / 3)
    assert ma["single_task"]["weakest"] == {"task": "b", "mean": 0.75}
    assert mb["single_task"]["per_seed"] == pytest.approx([2.25 / 3, 2.5 / 3, 2.5 / 3])
    assert mb["single_task"]["weakest"]["task"] == "a"
    assert mb["oracle_per_seed"] == ["simulator state", "simulator state", "scripted expert after the switch"]
    assert not mb["oracle_agrees"]
    assert "B: the seeds' checkpoints disagree on the oracle" in text and "from the --single summaries" in text
    with pytest.raises(UserError, match="other weights"):    # a single-task summary of another checkpoint
        run(["A=" + ",".join(a), "B=" + ",".join(b)], single=f"A={','.join(sa[::-1])}")


def test_refusals(grid):
    tmp, a, b = grid
    ca = checkpoint(tmp, "A")
    with pytest.raises(UserError, match="B: 2 summaries, A has 3"):
        run(["A=" + ",".join(a), "B=" + ",".join(b[:2])])
    other_seed = write(tmp, "B2e", records(0.5), ca, "e" * 64, eval_seed=1)
    with pytest.raises(UserError, match=r"differ in eval seed \(0 vs 1\)"):
        run(["A=" + ",".join(a), "B=" + ",".join(b[:2] + [other_seed])])
    with pytest.raises(UserError, match="same weights"):
        run(["A=" + ",".join(a), "B=" + ",".join([b[0], b[1], b[0]])])
    bare = write(tmp, "bare", records(0.5), ca, "f" * 64, provenance=False)
    with pytest.raises(UserError, match="no provenance"):
        run(["A=" + ",".join(a), "B=" + ",".join(b[:2] + [bare])])
    with pytest.raises(UserError, match="LABEL=SUMMARY"):
        run(["A" + ",".join(a)])


def test_command_line(grid):
    tmp, a, b = grid
    tool = str(ROOT / "tools" / "seed_report.py")
    r = subprocess.run([sys.executable, tool, "A=" + ",".join(a), "B=" + ",".join(b[:2])], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 1 and r.stdout == "" and r.stderr.count("\n") == 1 and r.stderr.startswith("error: B: 2")
    r = subprocess.run([sys.executable, tool, "A=" + ",".join(a[:2]), "B=" + ",".join(b[:2])], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("| method | seeds |")
    assert "fewer than 3 training seeds (A, B)" in r.stdout


def test_results_index_table_over_training_seeds(grid, monkeypatch):
    tmp, a, b = grid
    monkeypatch.setattr(results_index, "ROOT", tmp)
    monkeypatch.setattr(results_index, "INDEX", tmp / "docs" / "results" / "index.json")
    for group, paths in (("A", a[:2]), ("B", b[:2])):
        for seed, p in enumerate(paths):
            assert results_index.main(["add", str(tmp / "runs" / p.split("/")[-2]), "--label", f"{group}-s{seed}",
                                       "--method", f"method {group}", "--group", group,
                                       "--train-seed", str(seed)]) == 0
    index = results_index.load(results_index.INDEX)
    assert [(e["group"], e["train_seed"]) for e in index["results"]] == [("A", 0), ("A", 1), ("B", 0), ("B", 1)]
    text = results_index.table(index)
    head, seeds = text.split("Over training seeds", 1)
    plain = {**index, "results": [{k: v for k, v in e.items() if k not in ("group", "train_seed")}
                                  for e in index["results"]]}
    every = results_index.table(index, all_rows=True).split("Over training seeds", 1)[0]
    assert results_index.table(plain) == every.rstrip("\n") + "\n"    # without groups: the table as before
    assert "A-s0" in every and "A-s0" not in head and "4 more entries are training seeds" in head   # one row per group
    rows = [r for r in seeds.splitlines() if r.startswith("| A") or r.startswith("| B")]
    assert rows[0] == "| A | quick | 2 (0, 1) | 0.375 ± 0.125 | reference | reference | 0.917 ± 0.083 |"
    b_seeds = [(11 * 0.5 + 1.0) / 12, 0.75]
    d = [b_seeds[0] - 0.25, b_seeds[1] - 0.5]
    cells = [(1.0 + 0.75) / 2 - 0.375] + [(0.5 + 0.75) / 2 - 0.375] * 11
    assert rows[1] == (f"| B [oracle] | quick | 2 (0, 1) | {np.mean(b_seeds):.3f} ± {se(b_seeds):.3f} | "
                       f"+{np.mean(d):.3f} ± {se(d):.3f} | +{np.mean(cells):.3f} ± {se(cells):.3f} (12 cells) | 1.000 ± 0.000 |")
    index["reference"] = "B"                                          # the index-level reference
    assert "| B [oracle] | quick | 2 (0, 1) | 0.646 ± 0.104 | reference |" in results_index.table(index)
    index["results"] = index["results"][:3]                            # B with one entry: no group of B
    assert "| B" not in results_index.table(index).split("Over training seeds", 1)[1]


def test_results_index_table_pairs_groups_only_on_their_own_evaluation_seed(grid, monkeypatch):
    tmp, a, b = grid
    monkeypatch.setattr(results_index, "ROOT", tmp)
    monkeypatch.setattr(results_index, "INDEX", tmp / "docs" / "results" / "index.json")
    ca, cb = tmp / "ckpt" / "A", tmp / "ckpt" / "B"     # the same checkpoints on fresh layouts (eval seed 2)
    e2 = {g: [write(tmp, f"{g}{s}e2", records(r), str(c), f"{g.lower()}{s}" * 32, eval_seed=2)
              for s, r in enumerate(rs)] for g, c, rs in (("A", ca, [0.5, 0.5]), ("B", cb, [0.75, 1.0]))}
    for group, paths in (("A", a[:2]), ("B", b[:2]), ("A on seed 2", e2["A"]), ("B on seed 2", e2["B"])):
        for seed, p in enumerate(paths):
            assert results_index.main(["add", str(Path(p).parent), "--label", f"{group}-s{seed}", "--method", "m",
                                       "--group", group, "--train-seed", str(seed)]) == 0
    seeds = results_index.table(results_index.load(results_index.INDEX)).split("Over training seeds", 1)[1]
    rows = {r.split(" | ")[0][2:]: r for r in seeds.splitlines() if r.startswith("| A") or r.startswith("| B")}
    assert rows["A"].startswith("| A | quick, eval seed 0 | 2 (0, 1) | 0.375 ± 0.125 | reference | reference |")
    assert rows["B [oracle]"].startswith("| B [oracle] | quick, eval seed 0 |") and "+0.271" in rows["B [oracle]"]
    # seed 2 has no index reference: its first group is its reference, B's Δ is paired on seed 2's layouts
    assert rows["A on seed 2"].startswith("| A on seed 2 | quick, eval seed 2 | 2 (0, 1) | 0.500 ± 0.000 | "
                                          "reference |")
    assert "| +0.375 ± 0.125 | +0.375 ± 0.000 (12 cells) |" in rows["B on seed 2 [oracle]"]
    assert "evaluation seed 2 (quick): Δ to A on seed 2." in seeds


def test_results_index_table_pairs_single_task_groups_only_on_the_same_grid(grid, monkeypatch):
    """Single-task groups of 4 and of 8 rollouts per task are two grids: each is its own comparison."""
    tmp, a, b = grid
    monkeypatch.setattr(results_index, "ROOT", tmp)
    monkeypatch.setattr(results_index, "INDEX", tmp / "docs" / "results" / "index.json")
    ca, cb = tmp / "ckpt" / "A", tmp / "ckpt" / "B"
    plain = {(g, n): [write(tmp, f"{g}{s}st{n}", records(1.0, same={0: r}, steps=[0]), str(c), f"{g.lower()}{s}{n}" * 16,
                            protocol="single_task", steps=[0], per_task=n) for s, r in enumerate(rates)]
             for g, c, n, rates in (("A", ca, 4, [0.5, 0.75]), ("B", cb, 4, [1.0, 1.0]), ("B", cb, 8, [0.25, 0.5]))}
    for group, paths in (("A", a[:2]), ("A plain", plain[("A", 4)]), ("B plain", plain[("B", 4)]),
                         ("B plain, 8 per task", plain[("B", 8)])):
        for seed, p in enumerate(paths):
            assert results_index.main(["add", str(Path(p).parent), "--label", f"{group}-s{seed}", "--method", "m",
                                       "--group", group, "--train-seed", str(seed)]) == 0
    seeds = results_index.table(results_index.load(results_index.INDEX)).split("Over training seeds", 1)[1]
    rows = {r.split(" | ")[0][2:]: r for r in seeds.splitlines() if r.startswith(("| A", "| B"))}
    assert rows["A plain"].startswith("| A plain | single_task, eval seed 0, 4 per task | 2 (0, 1) |")
    assert rows["B plain [oracle]"].startswith("| B plain [oracle] | single_task, eval seed 0, 4 per task |")
    assert rows["B plain, 8 per task [oracle]"].startswith(
        "| B plain, 8 per task [oracle] | single_task, eval seed 0, 8 per task | 2 (0, 1) | — | reference | reference |")
    assert "evaluation seed 0 (single_task, 8 per task): Δ to B plain, 8 per task." in seeds
    assert rows["A"].startswith("| A | quick, eval seed 0 | 2 (0, 1) | 0.375 ± 0.125 | reference |")


def test_a_committed_result_whose_run_directory_is_gone_keeps_its_oracle_tag(tmp_path, capsys):
    """Results are evaluated from run directories (gitignored); on a fresh clone the committed copy with the
    same weights (the results index) tells which oracle made the training data."""
    entry = next(r for r in results_index.load()["results"] if r["label"] == "SRBCspread_w4_s0")
    s = steer_scores.load_summary(str(ROOT / entry["summary"]))
    s["provenance"]["policy"]["checkpoint"] = str(tmp_path / "gone" / "policy")
    assert steer_scores.summary_checkpoint(s) == str(ROOT / entry["checkpoint"])
    assert steer_scores.oracle_of(steer_scores.summary_checkpoint(s)) == "simulator state" == entry["oracle_reason"]
    s["provenance"]["policy"]["weights_sha256"] = "0" * 64      # weights nobody committed: nothing to read
    assert steer_scores.summary_checkpoint(s) == ""
    d = tmp_path / "gone_run"
    d.mkdir()
    s["provenance"]["policy"]["weights_sha256"] = entry["weights_sha256"]
    (d / "summary.json").write_text(json.dumps(s))
    seed_report.main(seed_report.Args(groups=(f"X={d}",)))
    assert "| X [oracle] | 1 |" in capsys.readouterr().out
