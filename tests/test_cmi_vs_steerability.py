"""tools/cmi_vs_steerability.py (H2): CMI of several checkpoints on one state set vs their scores."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import cmi_vs_steerability as h2
from cli import UserError

ROOT = Path(__file__).resolve().parents[1]

RUNS = {"base": ("base", 0.251), "SteerGen": ("steergen", 0.30), "ReSteer": ("resteer", 0.42)}
PROTOCOL = {"quick": True, "switch_steps": [0, 20, 40, 60, 80], "repeats": 10, "step_limit": 300,
            "sources": "all", "targets": "all"}


def evals(tmp_path):
    """Each committed checkpoint with a quick-protocol tools/evaluate.py summary in an eval directory
    (the fields this tool reads; the committed summaries moved with the results reorganisation)."""
    runs = []
    for label, (ck, score) in RUNS.items():
        d = tmp_path / "eval" / label
        d.mkdir(parents=True)
        (d / "summary.json").write_text(json.dumps({
            "config": dict(PROTOCOL), "steerability_score": score, "steerability_score_se": 0.02,
            "score_by_switch_step": {"0": 0.8, "20": score}}))
        runs.append(f"{label}={ROOT / 'ckpt' / ck / 'policy'}:{d}")
    return runs


def args(tmp_path, runs, **kw):
    return h2.Args(runs=",".join(runs), states=str(ROOT / "data" / "demos"), episodes_per_task=1, steps="0:20:10",
                   samples=8, threads=1, out=str(tmp_path / "h2"), **kw)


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
    out = capsys.readouterr().out
    assert "Pearson r (CMI vs steerability, 3 checkpoints)" in out
    assert "| ÷ log L |" in out and "| ÷ H(A|s) |" in out and "| raw I(A;L|s), nats |" in out
    # the three variants: r, its bootstrap interval, Spearman rho, n
    corr = res["correlations"]
    assert set(corr) == {"cmi", "cmi_normalized", "cmi_normalized_entropy"}
    assert corr["cmi_normalized"]["pearson_r"] == res["pearson_r"]
    overall = [json.loads((tmp_path / "h2" / f"cmi_{lb}" / "cmi_summary.json").read_text())["overall"] for lb in RUNS]
    assert [r["cmi_raw"] for r in rows] == [o["cmi"] for o in overall]
    assert [r["cmi_normalized_entropy"] for r in rows] == [o["cmi_normalized_entropy"] for o in overall]
    for key, v in corr.items():
        assert v["n"] == 3 and v["bootstrap"]["resamples"] == 2000
        x = [r[v["row_key"]] for r in rows]
        assert v["pearson_r"] == pytest.approx(np.corrcoef(x, scores)[0, 1])
        assert v["ci95"][0] - 1e-9 <= v["pearson_r"] <= v["ci95"][1] + 1e-9
        assert 0 < v["bootstrap"]["skipped_zero_variance"] < 2000      # n = 3: ~1/9 of resamples are flat
        assert v["spearman_rho"] in (-1.0, -0.5, 0.5, 1.0)
    assert saved["correlations"] == json.loads(json.dumps(corr))
    # a re-run reuses every checkpoint's CMI (nothing resampled) and gives the same answer
    mtimes = [(tmp_path / "h2" / f"cmi_{lb}" / "cmi_summary.json").stat().st_mtime_ns for lb in RUNS]
    assert h2.main(args(tmp_path, runs))["pearson_r"] == res["pearson_r"]
    assert mtimes == [(tmp_path / "h2" / f"cmi_{lb}" / "cmi_summary.json").stat().st_mtime_ns for lb in RUNS]
    # another noise scale is another CMI: recomputed (not reused), recorded in each config
    res2 = h2.main(args(tmp_path, runs, noise_scale=0.5, bootstrap=0))
    cfgs = [json.loads((tmp_path / "h2" / f"cmi_{lb}" / "cmi_summary.json").read_text())["config"] for lb in RUNS]
    assert [c["noise_scale"] for c in cfgs] == [0.5] * 3
    assert [r["cmi"] for r in res2["runs"]] != cmis
    assert res2["correlations"]["cmi"]["ci95"] is None and res2["config"]["noise_scale"] == 0.5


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
