"""tools/interpolate_policy.py: weights on the line between two checkpoints, provenance, refusals.

    .venv/bin/python -m pytest -q tests/test_interpolate.py
"""
import json

import numpy as np
import pytest
import torch

import interpolate_policy as ip
import steer_scores
import waypoints
from cli import UserError
from policy import model as pm

TASKS = list(waypoints.TASKS.values())


def policy(path, seed, hidden=32, info=None):
    torch.manual_seed(seed)
    cfg = pm.ModelConfig(hidden=hidden, obs_hidden=32, word_dim=8, lang_hidden=32, time_dim=8)
    pol = pm.FlowPolicy(cfg, pm.build_vocab(TASKS), TASKS, np.zeros(cfg.obs_dim), np.full(cfg.obs_dim, 0.2),
                        info or {})
    pol.save(str(path))
    return str(path)


def weights(path):
    return {k: v.detach().double().numpy() for k, v in pm.load(path).state_dict().items()}


def test_alpha_ends_and_middle_and_provenance(tmp_path, capsys):
    a = policy(tmp_path / "a", 0, info={"oracle": "simulator state"})
    b = policy(tmp_path / "b", 1)
    wa, wb = weights(a), weights(b)
    for alpha in (0.0, 0.25, 1.0):
        out = str(tmp_path / f"o{alpha}")
        assert ip.main(ip.Args(a=a, b=b, alpha=alpha, out=out)) == 0
        w = weights(out)
        for k in wa:
            np.testing.assert_allclose(w[k], (1 - alpha) * wa[k] + alpha * wb[k], atol=1e-6)
    printed = json.loads(capsys.readouterr().out.splitlines()[-1])
    cfg = json.loads((tmp_path / "o1.0" / "config.json").read_text())
    assert printed["sha256"] == cfg["files"]["weights.npz"]
    info = cfg["info"]
    assert info["interpolate"]["alpha"] == 1.0 and info["interpolate"]["b"]["path"] == b
    assert info["interpolate"]["a"]["sha256"] == json.loads((tmp_path / "a" / "config.json").read_text())["files"]["weights.npz"]
    assert info["oracle"] == "simulator state" and steer_scores.oracle_of(str(tmp_path / "o1.0")) == "simulator state"
    # deterministic: the same inputs give the same weight bytes; a rerun replaces the directory
    ip.main(ip.Args(a=a, b=b, alpha=1.0, out=str(tmp_path / "o1.0")))
    assert json.loads((tmp_path / "o1.0" / "config.json").read_text())["files"] == cfg["files"]


def test_refuses_other_lineage_bad_alpha_and_bad_checkpoint(tmp_path):
    a = policy(tmp_path / "a", 0)
    wide = policy(tmp_path / "wide", 0, hidden=64)
    with pytest.raises(UserError, match="differ in 'model'"):
        ip.main(ip.Args(a=a, b=wide, alpha=0.5, out=str(tmp_path / "o")))
    with pytest.raises(UserError, match="alpha"):
        ip.main(ip.Args(a=a, b=a, alpha=1.5, out=str(tmp_path / "o")))
    (tmp_path / "junk").mkdir()
    with pytest.raises(UserError, match="not a checkpoint"):
        ip.main(ip.Args(a=a, b=str(tmp_path / "junk"), alpha=0.5, out=str(tmp_path / "o")))
    assert not (tmp_path / "o").exists()
