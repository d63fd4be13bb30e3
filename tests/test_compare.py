"""tools/compare_policies.py: the demo's side-by-side evaluation through real processes."""
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
import compare_policies  # noqa: E402
import pytest  # noqa: E402
from cli import UserError  # noqa: E402


def test_same_checkpoint_twice_gives_identical_columns(tmp_path, capsys):
    """Two labels of one checkpoint: the evaluations are deterministic, so every difference is 0."""
    ck = str(ROOT / "ckpt" / "base" / "policy")
    args = compare_policies.Args(checkpoints=f"{ck},{ck}", labels="a,b", out=str(tmp_path),
                                 sources="3", targets="3,4", envs=4)
    assert compare_policies.main(args) == 0
    table = capsys.readouterr().out
    assert table.startswith("| metric | a | b | Δ b |")
    ra = [json.loads(x) for x in (tmp_path / "a" / "rollouts.jsonl").read_text().splitlines()]
    rb = [json.loads(x) for x in (tmp_path / "b" / "rollouts.jsonl").read_text().splitlines()]
    key = lambda r: (r["source"], r["target"], r["k"], r["repeat"])  # noqa: E731
    assert len(ra) == 10 and sorted((key(r), r["success"], r["steps"]) for r in ra) == \
        sorted((key(r), r["success"], r["steps"]) for r in rb)
    deltas = [line.rsplit("|", 2)[1].strip() for line in table.splitlines()[2:] if line.startswith("|")]
    assert deltas and all(d in ("+0.000", "+0.000 ± 0.000", "-") for d in deltas)
    assert (tmp_path / "score_by_switch_step.png").stat().st_size > 0
    assert (tmp_path / "comparison.md").read_text().strip() == table.strip()
    assert (tmp_path / "a" / "summary.json").exists() and list((tmp_path / "a").glob("*.png"))


def test_bad_arguments(tmp_path):
    with pytest.raises(UserError, match="pair up"):
        compare_policies.main(compare_policies.Args(checkpoints="x,y", labels="a", out=str(tmp_path)))
    with pytest.raises(UserError, match="no policy checkpoint"):
        compare_policies.main(compare_policies.Args(checkpoints=str(tmp_path), labels="a", out=str(tmp_path)))


# ---------------------------------------------------------------------------- steer_scores compare (no processes)
import math  # noqa: E402

import numpy as np  # noqa: E402
import steer_scores  # noqa: E402

TASKS, STEPS = ["a", "b", "c"], [0, 20]


def _summary(rate):
    """A summary of one rollout per (source, target, k) cell with success rate(i, j, k)."""
    recs = [{"source": i, "target": j, "k": k, "success": rate(i, j, k)}
            for i in range(3) for j in range(3) for k in STEPS]
    return steer_scores.summarize(recs, TASKS, STEPS, {}), recs


def test_paired_se_matches_hand_computation(tmp_path):
    a, _ = _summary(lambda i, j, k: (i + j + k // 20) % 2 == 0)
    b, recs_b = _summary(lambda i, j, k: (i * j + k) % 3 != 0)
    ra, rb = steer_scores.cell_rates(a), steer_scores.cell_rates(b)
    cross = [(TASKS[i], TASKS[j], str(k)) for i in range(3) for j in range(3) for k in STEPS if i != j]
    d = np.array([rb[c] - ra[c] for c in cross])
    m, se, n = steer_scores.paired(ra, rb, lambda c: c[0] != c[1])
    assert n == 12 and math.isclose(m, d.mean()) and math.isclose(se, d.std(ddof=1) / math.sqrt(12))
    table = steer_scores.compare([a, b], ["A", "B"])
    head = next(line for line in table.splitlines() if line.startswith("| steerability"))
    assert head.rsplit("|", 2)[1].strip() == f"{d.mean():+.3f} ± {d.std(ddof=1) / math.sqrt(12):.3f}"
    src = [rb[c] - ra[c] for c in cross if c[0] == "b"]          # the per-source row: its own cells
    row = next(line for line in table.splitlines() if line.startswith("| source: b"))
    assert row.rsplit("|", 2)[1].strip() == f"{np.mean(src):+.3f} ± {np.std(src, ddof=1) / math.sqrt(len(src)):.3f}"
    # a summary without per-cell tables: the cells come from the rollouts.jsonl next to it
    bare = {k: v for k, v in b.items() if k != "per_task"}
    bare["per_task"] = {t: {kk: vv for kk, vv in b["per_task"][t].items() if kk != "success_rate"} for t in TASKS}
    (tmp_path / "rollouts.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs_b))
    assert steer_scores.cell_rates(bare, str(tmp_path / "summary.json")) == rb
    # neither: the difference without ±, said once
    t2 = steer_scores.compare([a, bare], ["A", "B"], [ra, None])
    assert head.split("|")[1] in t2 and "±" not in next(x for x in t2.splitlines()
                                                       if x.startswith("| steerability")).rsplit("|", 2)[1]
    assert sum("no per-cell rates" in x for x in t2.splitlines()) == 1


def test_oracle_label_and_overlay_figure(tmp_path, capsys):
    assert steer_scores.oracle_of(str(ROOT / "ckpt" / "resteer_x")) == "scripted expert after the switch"
    assert steer_scores.oracle_of(str(ROOT / "ckpt" / "base" / "policy")) == ""
    # an explicit record in a checkpoint's info, found through the init chain
    (tmp_path / "root").mkdir()
    (tmp_path / "root" / "config.json").write_text(json.dumps({"info": {"oracle": "simulator state"}}))
    (tmp_path / "child").mkdir()
    (tmp_path / "child" / "config.json").write_text(json.dumps({"info": {"init": {"path": str(tmp_path / "root")}}}))
    assert steer_scores.oracle_of(str(tmp_path / "child")) == "simulator state"
    # a copy of SteerGen's bridges under another name (dataset.py --split-task) is still simulator state
    import dataset
    dataset.save(str(tmp_path / "t00.rsd.zst"), {"step": np.zeros(1, np.int32)}, {"options": {"source": "steergen"}})
    (tmp_path / "split").mkdir()
    (tmp_path / "split" / "config.json").write_text(json.dumps({"info": {"datasets": [{"path": str(tmp_path / "t00.rsd.zst")}]}}))
    assert steer_scores.oracle_of(str(tmp_path / "split")) == "simulator state"
    a, _ = _summary(lambda i, j, k: i == j)
    b, _ = _summary(lambda i, j, k: k == 0 or i != j)
    for n, s in (("a", a), ("b", b)):
        (tmp_path / n).mkdir()
        (tmp_path / n / "summary.json").write_text(json.dumps(s))
    plot = tmp_path / "curves.png"
    args = steer_scores.Args([f"base={tmp_path / 'a' / 'summary.json'}", f"X={tmp_path / 'b' / 'summary.json'}"],
                             str(plot), "," + str(ROOT / "ckpt" / "resteer_x"))
    assert steer_scores.main(args) == 0
    out = capsys.readouterr().out
    assert out.startswith("| metric | base | X [oracle] | Δ X [oracle] |")
    assert "[oracle]: training data made with a scripted expert after the switch; not available on a robot" in out
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    paths = steer_scores.plots(b, str(tmp_path / "b"), label="X [oracle]")
    assert all(Path(p).stat().st_size > 0 for p in paths)


def test_progress_lines_end_with_newline_off_a_terminal():
    import io

    import cli
    buf = io.StringIO()                     # not a tty: full lines, rate-limited, the last one at done()
    p = cli.Progress(every_s=3600, stream=buf)
    for n in range(5):
        p(f"x: {n}/5")
    p.done()
    assert buf.getvalue() == "x: 0/5\nx: 4/5\n"


def test_switched_checkpoint_answers_after_the_switch_only(tmp_path, capsys):
    """--switched-checkpoints: k = 0 rollouts (no switch) are the base's record for record; after a switch the
    other checkpoint acts, and the summary names both (an [oracle] one makes the pair [oracle])."""
    ck, after = str(ROOT / "ckpt" / "base" / "policy"), "ckpt/resteer_conv_w4_s0/policy"
    args = compare_policies.Args(checkpoints=f"{ck},{ck}", labels="base,gate", switched_checkpoints="," + after,
                                 out=str(tmp_path), sources="3", targets="3,4", envs=4)
    assert compare_policies.main(args) == 0
    assert "| gate [oracle] |" in capsys.readouterr().out.splitlines()[0]
    runs = {x: {(r["source"], r["target"], r["k"], r["repeat"]): (r["success"], r["steps"], r["first_success_step"])
                for r in map(json.loads, (tmp_path / x / "rollouts.jsonl").read_text().splitlines())}
            for x in ("base", "gate")}
    assert runs["base"].keys() == runs["gate"].keys() and len(runs["base"]) == 10
    assert all(runs["base"][c] == runs["gate"][c] for c in runs["base"] if c[2] == 0)
    assert any(runs["base"][c] != runs["gate"][c] for c in runs["base"] if c[2] > 0)
    pol = json.loads((tmp_path / "gate" / "summary.json").read_text())["provenance"]["policy"]
    assert pol["checkpoint"].endswith(f'{{"switched_checkpoint":"{after}","switched_sha256":"'
                                      + __import__("cli").weights_sha256(after) + '"}')
    with pytest.raises(UserError, match="--switched-checkpoints"):
        compare_policies.Args(checkpoints=f"{ck},{ck}", labels="a,b", switched_checkpoints=after,
                              out=str(tmp_path)).check()
