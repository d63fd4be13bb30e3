"""H2 additions: CMI ÷ H(A|s), the scorer's --noise-scale, the bootstrap interval of Pearson r.

    cd /work/main && .venv/bin/python -m pytest -q tests/test_cmi_h2.py
"""
import json
import math
import os

import numpy as np
import pytest

import cmi
import cmi_estimators as ce
import cmi_vs_steerability as h2
import lcmlog
from conftest import TASKS
from test_cmi import _events, setup  # noqa: F401  (setup: a fixture)


# ---------------------------------------------------------------------------- I / H(A|s)
def _determined(n, seed, scale=1.0):
    """10 unit-variance 3-D Gaussians 10 sigma apart: I = log 10, H(A|s) = H(N(0, I_3)) + log 10."""
    x = np.random.default_rng(seed).normal(size=(10, n, 3)) + 10 * np.arange(10)[:, None, None]
    return x * scale


def test_entropy_normalisation_has_the_known_answer():
    h_true = 1.5 * math.log(2 * math.pi * math.e) + math.log(10)
    for s in (0, 1, 2):
        r = ce.estimate(_determined(32, s))
        assert abs(r["H_pooled"] - h_true) < 0.3
        assert r["cmi_normalized_entropy"] == pytest.approx(r["cmi"] / r["H_pooled"])
        assert abs(r["cmi_normalized_entropy"] - math.log(10) / h_true) < 0.02      # 0.351
        assert r["cmi_normalized"] == pytest.approx(1.0)                            # ÷ log L: saturated
    # language-blind: I ~ 0, so both ratios ~ 0
    blind = ce.estimate(np.random.default_rng(0).normal(size=(10, 32, 3)))
    assert blind["cmi_normalized_entropy"] < 0.02 and blind["H_pooled"] > 0


def test_entropy_normalisation_undefined_where_the_differential_entropy_is_not_positive():
    # the same samples in units 1000x smaller: I(A;L|s) is unchanged, H(A|s) drops by 3 log 1000
    a, b = ce.estimate(_determined(32, 0)), ce.estimate(_determined(32, 0, 1e-3))
    assert b["cmi"] == pytest.approx(a["cmi"]) and b["H_pooled"] == pytest.approx(a["H_pooled"] + 3 * math.log(1e-3))
    assert b["H_pooled"] < 0 and b["cmi_normalized_entropy"] is None
    assert ce.entropy_ratio(1.0, 0.0) is None and ce.entropy_ratio(1.0, None) is None
    assert ce.estimate(np.zeros((10, 8, 3)))["cmi_normalized_entropy"] is None          # all identical
    p = ce.estimate(_determined(32, 0), "paper")
    assert p["cmi_normalized_entropy"] == pytest.approx(p["cmi_normalized"])           # paper: cmi / H_pooled
    # the scorer's summaries: mean over the defined states, the rest counted
    recs = [{"sim_id": "s", "env_id": 0, "episode_id": e, "layout_seed": e, "step": 0, "source": 0,
             "cmi": 1.0, "cmi_normalized": 0.5, "cmi_normalized_entropy": v, "cmi_per_instruction": [0.0, 1.0]}
            for e, v in enumerate([0.2, 0.4, None])]
    summ, _, _ = cmi.summarize(recs, ["a", "b"], cmi.Args(log="x", checkpoint="y"))
    for part in (summ["overall"], summ["per_source_task"]["0"]):
        assert part["cmi_normalized_entropy"] == pytest.approx(0.3)
        assert part["cmi_normalized_entropy_undefined"] == 1
        assert part["cmi_normalized"] == 0.5


# ---------------------------------------------------------------------------- --noise-scale
@pytest.fixture(scope="module")
def tiny(setup):
    return setup            # test_cmi's tiny checkpoint and session log


def _run(d, name, ckpt, log, **kw):
    out = d / name
    assert cmi.main(cmi.Args(log=log, checkpoint=ckpt, steps="0:21:10", samples=8, out=str(out), plots=False,
                             **kw)) == 0
    lines = [json.loads(x) for x in open(out / "cmi_states.jsonl")]
    summ = json.loads((out / "cmi_summary.json").read_text())
    return lines[0]["config"], lines[1:], summ


def test_noise_scale_one_is_the_default_and_other_scales_change_the_samples(tiny):
    d, ckpt, log = tiny
    c0, s0, m0 = _run(d, "default", ckpt, log)
    c1, s1, m1 = _run(d, "one", ckpt, log, noise_scale=1.0)
    c5, s5, m5 = _run(d, "half", ckpt, log, noise_scale=0.5)
    assert c0["noise_scale"] == c1["noise_scale"] == 1.0 and c5["noise_scale"] == 0.5
    assert m5["config"]["noise_scale"] == 0.5
    assert s0 == s1 and len(s0) == 6                                   # identical records, bit for bit
    strip = lambda m: {k: v for k, v in m.items() if k not in ("config", "timing_s")}  # noqa: E731
    assert strip(m0) == strip(m1)
    assert [r["seed"] for r in s5] == [r["seed"] for r in s0]          # same seeds, different noise
    assert all(a["cmi_per_instruction"] != b["cmi_per_instruction"] for a, b in zip(s0, s5))
    assert all("cmi_normalized_entropy" in r for r in s0)


def test_scaled_sampler_draws_the_unscaled_noise_times_the_scale(tiny):
    d, ckpt, log = tiny
    from resteer import observation_t
    o = next(observation_t.decode(e.data) for e in lcmlog.read(log) if e.channel == "RESTEER_OBS")
    sm = cmi.Sampler(cmi.Args(log=log, checkpoint=ckpt, samples=4, noise_scale=1.0), None)
    ref = sm.backend.samples(o, TASKS, 4, 123)
    assert np.array_equal(sm.scaled(o, TASKS, 4, 123), ref)           # the same draw as model.sample(seed)
    sm.args.noise_scale = 0.0                                          # no noise: every sample is the mode
    z = sm(o, TASKS, 123)
    assert z.shape == ref.shape and np.allclose(z, z[:, :1]) and not np.allclose(ref, ref[:, :1])


def test_noise_scale_over_the_bus_is_refused(tiny):
    d, ckpt, log = tiny
    with pytest.raises(cmi.UserError, match="--noise-scale 0.5 needs in-process sampling"):
        cmi.main(cmi.Args(log=log, via_bus=True, instructions_from=ckpt, noise_scale=0.5, out=str(d / "bus")))
    with pytest.raises(cmi.UserError, match="--noise-scale must be >= 0"):
        cmi.main(cmi.Args(log=log, checkpoint=ckpt, noise_scale=-1.0, out=str(d / "neg")))
    assert not os.path.exists(d / "bus")


# ---------------------------------------------------------------------------- bootstrap of r
def test_bootstrap_interval_perfect_and_random():
    x = np.arange(10.0)
    b = h2.bootstrap_r(x, 2 * x + 1, 2000, 0)
    assert h2.pearson(x, 2 * x + 1) == pytest.approx(1.0)
    assert b["ci"][0] == pytest.approx(1.0) and b["ci"][1] == pytest.approx(1.0)   # narrow: [1, 1]
    rng = np.random.default_rng(1)
    xr, yr = rng.normal(size=12), rng.normal(size=12)
    r = h2.pearson(xr, yr)
    br = h2.bootstrap_r(xr, yr, 2000, 0)
    assert -1 <= br["ci"][0] < r < br["ci"][1] <= 1 and br["ci"][1] - br["ci"][0] > 0.5
    assert br["skipped_zero_variance"] == 0
    assert h2.bootstrap_r(xr, yr, 2000, 0) == br                                   # seeded
    assert h2.bootstrap_r(xr, yr, 0, 0)["ci"] is None                              # off
    # 3 runs: a resample drawing one run three times has no spread: skipped and counted (~1/9)
    b3 = h2.bootstrap_r([0.1, 0.2, 0.4], [0.3, 0.2, 0.5], 2000, 0)
    assert 150 < b3["skipped_zero_variance"] < 300 and b3["ci"] is not None
    # non-finite runs (e.g. CMI ÷ H undefined) are left out
    assert h2.bootstrap_r([0.0, 1.0, 2.0, np.nan], [0.0, 1.0, 2.0, 5.0], 100, 0)["ci"] == pytest.approx([1.0, 1.0])


def test_spearman_rank_correlation():
    x = np.linspace(0, 3, 8)
    assert h2.spearman(x, np.exp(3 * x)) == pytest.approx(1.0) and h2.pearson(x, np.exp(3 * x)) < 0.9
    assert h2.spearman(x, -x) == pytest.approx(-1.0)
    assert list(h2.ranks([1.0, 2.0, 2.0, 3.0])) == [0.0, 1.5, 1.5, 3.0]
    assert h2.spearman([1, 2], [1, 2]) is None
