"""tools/switch_outcomes.py: each switched rollout sorted by what it ended with; pooled seeds; clear errors."""
import json

import pytest

import switch_outcomes as so
from cli import UserError

TASKS = ["open the drawer", "put the bowl on the plate", "turn on the stove"]


def write_eval(d, records):
    d.mkdir(parents=True)
    (d / "summary.json").write_text(json.dumps({"format": "resteer-eval-summary", "task_instructions": TASKS,
                                                "tasks": ["a", "b", "c"]}))
    (d / "rollouts.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


def rec(i, j, k, success=False, first=(-1, -1, -1)):
    return {"source": i, "target": j, "k": k, "repeat": 0, "success": success, "first_success_step": list(first)}


def test_outcomes_by_k_and_source(tmp_path, capsys):
    write_eval(tmp_path / "s0", [rec(0, 1, 20, True, (-1, 90, -1)),   # target
                                 rec(0, 1, 60, first=(120, -1, -1)),    # finished the source instead
                                 rec(0, 1, 60, first=(-1, -1, 200)),    # a third task
                                 rec(2, 1, 60),                         # nothing: a timeout
                                 rec(1, 1, 0, True, (-1, 50, -1))])     # j == i: not a switch, not counted
    write_eval(tmp_path / "s1", [rec(2, 0, 60)])
    out = tmp_path / "o.json"
    so.main(so.Args([f"X={tmp_path / 's0'},{tmp_path / 's1'}"], json=str(out)))
    rows = json.loads(out.read_text())["policies"][0]["rows"]
    assert rows == {"20": {"target": 1, "source": 0, "other": 0, "nothing": 0},
                    "60": {"target": 0, "source": 1, "other": 1, "nothing": 2}}
    table = capsys.readouterr().out
    assert "**X**" in table and "| 60 | 4 | 0.000 | 0.250 | 0.250 | 0.500 |" in table and "| all | 5 |" in table
    so.main(so.Args([str(tmp_path / "s0")], by="source", json=str(out)))
    rows = json.loads(out.read_text())["policies"][0]["rows"]
    assert set(rows) == {TASKS[0], TASKS[2]} and rows[TASKS[0]]["source"] == 1 and rows[TASKS[2]]["nothing"] == 1


def test_bad_inputs_are_one_clear_error(tmp_path):
    with pytest.raises(UserError, match="not an evaluation directory"):
        so.main(so.Args([str(tmp_path / "missing")]))
    write_eval(tmp_path / "old", [{"source": 0, "target": 1, "k": 20, "success": False}])
    with pytest.raises(UserError, match="first_success_step"):
        so.main(so.Args([str(tmp_path / "old")]))
    with pytest.raises(UserError, match="--by"):
        so.Args([str(tmp_path / "old")], by="target").check()
