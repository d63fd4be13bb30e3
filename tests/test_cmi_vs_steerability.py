"""tools/cmi_vs_steerability.py (H2): CMI of several checkpoints on one state set vs their scores."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import cmi_vs_steerability as h2
from cli import UserError

ROOT = Path(__file__).resolve().parents[1]

RUNS = {"base": ("base", "base_quick_n05"), "SteerGen": ("steergen", "steergen_ft_quick_n05"),
        "ReSteer": ("resteer", "resteer_quick_n05")}


def evals(tmp_path):
    """Each committed checkpoint with its committed quick-protocol summary in an eval directory."""
    runs = []
    for label, (ck, summ) in RUNS.items():
        d = tmp_path / "eval" / label
        d.mkdir(parents=True)
        shutil.copy(ROOT / "docs" / "results" / f"{summ}_summary.json", d / "summary.json")
        runs.append(f"{label}={ROOT / 'ckpt' / ck / 'policy'}:{d}")
    return runs


def args(tmp_path, runs):
    return h2.Args(runs=",".join(runs), states=str(ROOT / "data" / "demos"), episodes_per_task=1, steps="0:20:10",
                   samples=8, threads=1, out=str(tmp_path / "h2"))


def test_pearson_over_checkpoints_and_reuse(tmp_path, capsys):
    runs = evals(tmp_path)
    res = h2.main(args(tmp_path, runs))
    rows = res["runs"]
    assert [r["label"] for r in rows] == list(RUNS)
    scores = [json.loads((tmp_path / "eval" / lb / "summary.json").read_text())["steerability_score"] for lb in RUNS]
    assert [r["steerability"] for r in rows] == scores
    cmis = [json.loads((tmp_path / "h2" / f"cmi_{lb}" / "cmi_summary.json").read_text())["overall"]["cmi_normalized"]
            for lb in RUNS]
    assert [r["cmi"] for r in rows] == cmis and len(set(cmis)) == 3      # different policies, different CMI
    assert res["pearson_r"] == pytest.approx(np.corrcoef(cmis, scores)[0, 1])
    states = json.loads((tmp_path / "h2" / "cmi_base" / "cmi_summary.json").read_text())["overall"]["states"]
    tasks = [d for d in (ROOT / "data" / "demos").iterdir() if d.is_dir() and any(d.glob("*.lcmlog.zst"))]
    assert tasks and states == len(tasks) * 2                            # 1 episode per task x steps 0, 10
    assert (tmp_path / "h2" / "cmi_vs_steerability.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "h2" / "h2.json").read_text())
    assert saved["pearson_r"] == res["pearson_r"] and saved["config"]["steps"] == "0:20:10"
    assert "Pearson r (CMI vs steerability, 3 checkpoints)" in capsys.readouterr().out
    # a re-run reuses every checkpoint's CMI (nothing resampled) and gives the same answer
    mtimes = [(tmp_path / "h2" / f"cmi_{lb}" / "cmi_summary.json").stat().st_mtime_ns for lb in RUNS]
    assert h2.main(args(tmp_path, runs))["pearson_r"] == res["pearson_r"]
    assert mtimes == [(tmp_path / "h2" / f"cmi_{lb}" / "cmi_summary.json").stat().st_mtime_ns for lb in RUNS]


def test_bad_runs_are_clear_errors(tmp_path):
    runs = evals(tmp_path)
    with pytest.raises(UserError, match="need at least 3 runs"):
        h2.main(args(tmp_path, runs[:2]))
    with pytest.raises(UserError, match="want LABEL=CHECKPOINT:EVAL_DIR"):
        h2.main(args(tmp_path, runs[:2] + ["nolabel"]))
    other = tmp_path / "eval" / "ReSteer" / "summary.json"
    s = json.loads(other.read_text())
    s["config"]["switch_steps"] = [0, 50]
    other.write_text(json.dumps(s))
    with pytest.raises(UserError, match="run ReSteer: its evaluation protocol"):
        h2.main(args(tmp_path, runs))
