"""The switch feature (ModelConfig.switch_steps): its values, the fine-tune that adds it, the live path.

    .venv/bin/python -m pytest -q tests/test_switch_feature.py
"""
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import dataset
import train_bc
from cli import UserError
from policy import model as pm
from test_policy import TASKS, synthetic


def test_values():
    step = np.array([0, 5, 20, 27, 28, 19, 40])
    since = np.array([0, 0, 20, 20, 20, 20, 0])
    assert pm.switch_feature(step, since, 8)[:, 0].tolist() == [0, 0, 1, 1, 0, 0, 0]   # initial instruction: 0


def test_model_features_and_messages():
    msgs = [SimpleNamespace(eef_pos=[0.1, 0, 0.3], eef_quat=[1, 0, 0, 0], gripper_opening_m=0.04,
                            gripper_command=-1.0, object_pose=[[0, 0, 0, 1, 0, 0, 0]] * 4,
                            fixture_pose=[[0, 0, 0, 1, 0, 0, 0]] * 3, fixture_joint_pos=[0] * 4,
                            joint_pos=[], joint_vel=[], step=s, instruction_step=20) for s in (20, 30)]
    obs = pm.obs_batch(msgs)
    plain = pm.model_features(obs, pm.ModelConfig())
    assert plain.shape == (2, 71)
    f = pm.model_features(obs, pm.ModelConfig(obs_dim=72, switch_steps=8))
    np.testing.assert_array_equal(f[:, :71], plain)
    assert f[:, 71].tolist() == [1.0, 0.0]
    del obs["instruction_step"]
    with pytest.raises(ValueError, match="instruction_step"):
        pm.model_features(obs, pm.ModelConfig(obs_dim=72, switch_steps=8))


def switched(path):
    """A synthetic dataset whose second half of episodes starts at a switch (step 10)."""
    synthetic(path, 6, 25, 0)
    a, meta = dataset.load(str(path))
    first = np.r_[0, np.flatnonzero(np.diff(a["episode"])) + 1]
    start = np.where(np.arange(len(first)) >= 3, 10, 0).astype(np.int32)
    a["step"] = (a["step"] + start[a["episode"]]).astype(np.int32)
    a["episode_step_start"], a["episode_frame_start"] = start, first.astype(np.int64)
    dataset.save(str(path), a, meta)
    return a


def test_fine_tune_adds_a_zero_column(tmp_path):
    a = switched(tmp_path / "d.rsd.zst")
    kw = dict(data=f"{tmp_path / 'd.rsd.zst'}:1", steps=16, batch=16, warmup=2, hidden=64, ckpt_every=8,
              progress=False)
    assert train_bc.main(train_bc.Args(out=str(tmp_path / "init"), **kw)) == 0
    base = pm.load(str(tmp_path / "init" / "policy"))
    # step 0 of the fine-tune is the init, whatever the new feature says
    wide = train_bc.with_switch_input(base, 8, 0.2, 0.4)
    f = pm.features(a, optional=False)[:4]
    z = torch.randn(4, 1, 70, generator=torch.Generator().manual_seed(0))
    ref = base.sample(f, [TASKS[0]] * 4, noise=z)
    for v in (0.0, 1.0):
        out = wide.sample(np.c_[f, np.full(4, v)], [TASKS[0]] * 4, noise=z)
        np.testing.assert_allclose(out, ref, atol=1e-6)
    assert train_bc.main(train_bc.Args(out=str(tmp_path / "sw"), init=str(tmp_path / "init"), switch_steps=8, **kw)) == 0
    pol = pm.load(str(tmp_path / "sw" / "policy"))
    assert (pol.cfg.switch_steps, pol.cfg.obs_dim) == (8, base.cfg.obs_dim + 1)
    assert pol.obs_enc[0].weight[:, -1].abs().sum() > 0        # the new column learned something
    on = pm.switch_feature(a["step"], a["episode_step_start"][a["episode"]], 8)[:, 0]
    assert 0 < on.sum() == 3 * 8                                 # the switched episodes' first 8 frames
    np.testing.assert_allclose(float(pol.obs_mean[-1]), on.mean(), rtol=1e-5)   # the mix's statistics
    with pytest.raises(UserError, match="switch_steps 8"):
        train_bc.main(train_bc.Args(out=str(tmp_path / "sw4"), init=str(tmp_path / "sw"), switch_steps=4, **kw))


def test_switch_data_limits_the_flag_to_listed_sets(tmp_path):
    switched(tmp_path / "d.rsd.zst")
    p = str(tmp_path / "d.rsd.zst")
    feats = train_bc.load_data([(p, 1.0), (p, 1.0)], 10, switch_steps=8, switch_only=[1])[0]
    half = len(feats) // 2
    assert feats[:half, -1].sum() == 0 and feats[half:, -1].sum() == 3 * 8
    assert train_bc.load_data([(p, 1.0), (p, 1.0)], 10, switch_steps=8)[0][:, -1].sum() == 2 * 3 * 8
    for bad in ("2", "x"):
        with pytest.raises(UserError, match="--switch-data"):
            train_bc.Args(data=f"{p}:1,{p}:1", out=str(tmp_path / "o"), switch_steps=8, switch_data=bad).check()
    with pytest.raises(UserError, match="needs --switch-steps"):
        train_bc.Args(data=f"{p}:1", out=str(tmp_path / "o"), switch_data="0").check()


def test_switch_weight_draws_the_first_frames_after_a_switch_more_often(tmp_path):
    switched(tmp_path / "d.rsd.zst")
    p = str(tmp_path / "d.rsd.zst")
    feats, *_, infos = train_bc.load_data([(p, 1.0), (p, 1.0)], 10, switch_steps=8, switch_only=[1])
    within = train_bc.switch_emphasis(feats, infos, 5.0)
    assert within[0] is None and set(np.unique(within[1])) == {1.0, 5.0}
    assert train_bc.switch_emphasis(feats, infos, 1.0) is None
    idx = train_bc.Sampler(infos, within)(np.random.default_rng(0), 200000)
    half = len(feats) // 2
    on = feats[half:, -1] > 0.5
    first = np.bincount(idx[idx >= half] - half, minlength=half)
    assert abs((idx < half).mean() - 0.5) < 0.01                 # the datasets' shares are kept
    expect = 5 * on.sum() / (5 * on.sum() + (~on).sum())
    assert abs(first[on].sum() / first.sum() - expect) < 0.01    # flagged frames x 5 within the set
    plain = train_bc.Sampler(infos)
    assert (plain(np.random.default_rng(1), 64) == train_bc.Sampler(infos, [None, None])(np.random.default_rng(1), 64)).all()
    with pytest.raises(UserError, match="--switch-weight needs --switch-steps"):
        train_bc.Args(data=f"{p}:1", out=str(tmp_path / "o"), switch_weight=4).check()


def test_resumes_a_run_saved_before_the_switch_options(tmp_path):
    switched(tmp_path / "d.rsd.zst")
    kw = dict(data=f"{tmp_path / 'd.rsd.zst'}:1", out=str(tmp_path / "r"), steps=16, batch=16, warmup=2,
              hidden=64, ckpt_every=8, progress=False)
    assert train_bc.main(train_bc.Args(stop_at=8, **kw)) == 0
    (state,) = (tmp_path / "r").glob("state-*")
    cfg = json.loads((state / "config.json").read_text())
    for k in ("switch_steps", "switch_data"):          # what an older train_bc wrote
        del cfg["train"][k]
    (state / "config.json").write_text(json.dumps(cfg))
    assert train_bc.main(train_bc.Args(**kw)) == 0       # resumed, not refused
    with pytest.raises(UserError, match="switch_steps"):
        train_bc.main(train_bc.Args(switch_steps=8, **dict(kw, steps=24)))
