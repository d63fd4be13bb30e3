"""Per-switch AUC of CMI vs success: the AUC itself, and the tool on recorded rollouts.

    .venv/bin/python -m pytest -q tests/test_cmi_switch_auc.py
"""
import json
from pathlib import Path

import numpy as np
import pytest

import cmi
import cmi_switch_auc as sa
import evaluate
import lcmlog
from cli import UserError
from conftest import TASKS
from test_cmi import _obs

ROOT = Path(__file__).resolve().parents[1]


def test_auc_counts_pairs_and_ties_within_strata():
    y = np.array([True, True, False, False])
    assert sa.auc(np.array([3.0, 4, 1, 2]), y) == 1.0
    assert sa.auc(np.array([1.0, 2, 3, 4]), y) == 0.0
    assert sa.auc(np.ones(4), y) == 0.5
    assert sa.auc(np.array([1.0, 2, 3]), np.array([True, True, True])) is None   # no failed switch
    # pooled, high x goes with success only because stratum 1 has both the high x and the successes;
    # inside each stratum x ranks success backwards
    x = np.array([1.0, 2, 10, 11, 0.5, 12, 9, 13])
    y = np.array([False, True, True, True, False, False, False, True])
    k = np.array([0, 0, 1, 1, 0, 1, 0, 1])
    strat = sa.auc(x, y, k)
    # stratum 0: x 1, 2, 0.5, 9 with success only at 2: beats 1 and 0.5, loses to 9 -> 2/3
    # stratum 1: x 10, 11, 12, 13 with failure only at 12: 13 beats it, 10 and 11 lose -> 1/3; pooled 3/6
    assert strat == pytest.approx(0.5)
    assert sa.auc(x, y) == pytest.approx(12 / 16)


def _eval_dir(tmp_path, records):
    d = tmp_path / "eval"
    d.mkdir()
    (d / "summary.json").write_text(json.dumps({"task_instructions": TASKS}))
    (d / "rollouts.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return d


def _record(src, tgt, k, success, seed):
    return {"source": src, "target": tgt, "k": k, "repeat": 0, "seed": seed, "success": success}


def _log(logs: Path, rec, ep):
    evs = []
    for step in range(0, rec["k"] + 3):
        o = _obs(ep, step, rec["source"])
        o.layout_seed = rec["seed"]
        evs.append((o.utime, "RESTEER_OBS", o.encode()))
    key = (rec["source"], rec["target"], rec["k"], rec["repeat"])
    lcmlog.write(str(logs / evaluate.record_name(key)), evs)


def test_switch_states_scored_from_logs_deterministically(tmp_path):
    recs = [_record(0, 3, 5, True, 40), _record(1, 4, 10, False, 41), _record(2, 0, 5, False, 42),
            _record(3, 1, 10, True, 43), _record(4, 2, 5, True, 44),
            _record(0, 0, 5, True, 45), _record(5, 6, 0, True, 46)]   # same task, no switch: not scored
    d = _eval_dir(tmp_path, recs)
    logs = tmp_path / "logs"
    logs.mkdir()
    for ep, r in enumerate(recs[:4]):   # the 5th switch has no log
        _log(logs, r, ep)
    args = sa.Args(eval=str(d), logs=str(logs), checkpoint=str(ROOT / "ckpt/base/policy"), samples=4, boot=50,
                   out=str(tmp_path / "out"))
    assert sa.main(args) == 0
    res = json.loads((tmp_path / "out/switch_auc.json").read_text())
    assert res["format"] == "resteer-switch-auc" and res["config"]["checkpoint"] == args.checkpoint
    assert res["switches"] == 4 and res["missing_logs"] == 1
    assert [(r["source"], r["target"], r["k"]) for r in res["rows"]] == [(0, 3, 5), (1, 4, 10), (2, 0, 5), (3, 1, 10)]
    for r in res["rows"]:
        assert r["toward_target"] == r["cmi_per_instruction"][r["target"]]
        assert 0 <= r["cmi"] <= np.log(10) + 1e-9 and r["endpoint_gap"] >= 0
    # the same numbers tools/cmi.py gives at that state
    cargs = cmi.Args(log="-", checkpoint=args.checkpoint, samples=4)
    o = _obs(0, 5, 0)
    o.layout_seed = 40
    want = cmi.score(o, TASKS, cmi.Sampler(cargs, None), cargs)[0]
    assert res["rows"][0]["cmi_per_instruction"] == want["cmi_per_instruction"]
    a = res["auc"]["toward_target"]
    x = np.array([r["toward_target"] for r in res["rows"]])
    y = np.array([r["success"] for r in res["rows"]])
    assert a["auc"] == sa.auc(x, y) and a["switches"] == 4 and a["successes"] == 2
    assert set(a["auc_by_k"]) == {"5", "10"}
    first = (tmp_path / "out/switch_auc.json").read_bytes()
    assert sa.main(args) == 0
    assert (tmp_path / "out/switch_auc.json").read_bytes() == first   # same seed, same bytes


def test_logs_of_another_evaluation_are_refused(tmp_path):
    r = _record(0, 3, 5, True, 40)
    d = _eval_dir(tmp_path, [r])
    logs = tmp_path / "logs"
    logs.mkdir()
    _log(logs, dict(r, seed=99), 0)
    args = sa.Args(eval=str(d), logs=str(logs), checkpoint=str(ROOT / "ckpt/base/policy"), samples=4, boot=0,
                   out=str(tmp_path / "out"))
    with pytest.raises(UserError, match="layout seed 99"):
        sa.main(args)
    (logs / evaluate.record_name((0, 3, 5, 0))).unlink()
    with pytest.raises(UserError, match="none of the 1 switch rollouts has a recorded log"):
        sa.main(args)


def test_logs_of_successes_only_are_refused(tmp_path):
    recs = [_record(0, 3, 5, True, 40), _record(1, 4, 10, False, 41)]
    d = _eval_dir(tmp_path, recs)
    logs = tmp_path / "logs"
    logs.mkdir()
    _log(logs, recs[0], 0)   # as evaluate.py --record-success-only leaves them
    args = sa.Args(eval=str(d), logs=str(logs), checkpoint=str(ROOT / "ckpt/base/policy"), samples=4, boot=0,
                   out=str(tmp_path / "out"))
    with pytest.raises(UserError, match="only successful switches have logs"):
        sa.main(args)
    assert not (tmp_path / "out/switch_auc.json").exists()
