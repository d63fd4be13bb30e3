"""Policy model and BC trainer: resume determinism, sampling, errors, co-training weights.

    .venv/bin/python -m pytest -q tests/test_policy.py
"""
import json
import os

import numpy as np
import pytest
import torch

import waypoints
import dataset
import train_bc
from policy import model as pm

TASKS = list(waypoints.TASKS.values())  # the scene's instructions, by task index


def synthetic(path, episodes=6, length=25, seed=0):
    """A small dataset in the tools/dataset.py layout; actions depend on state and task."""
    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ("episode", "step", "task_id", "action", "eef_pos", "eef_quat",
                            "gripper_opening_m", "gripper_command", "object_pose", "fixture_pose",
                            "fixture_joint_pos")}
    for e in range(episodes):
        task = e % len(TASKS)
        pos = rng.uniform(-0.3, 0.3, 3)
        fix = np.tile(np.r_[rng.uniform(-0.4, 0.4, 3), 1, 0, 0, 0], (3, 1))
        for s in range(length):
            target = np.array([0.1 * (task % 3), -0.1, 0.2])
            act = np.r_[np.clip((target - pos) * 5, -1, 1), 0, 0, 0, 1.0 if s > length // 2 else -1.0]
            q = rng.normal(size=4)
            obj = np.concatenate([rng.uniform(-0.3, 0.3, (4, 3)), rng.normal(size=(4, 4))], 1)
            for k, v in (("episode", e), ("step", s), ("task_id", task), ("action", act),
                         ("eef_pos", pos), ("eef_quat", q / np.linalg.norm(q)),
                         ("gripper_opening_m", 0.04), ("gripper_command", -1.0), ("object_pose", obj),
                         ("fixture_pose", fix), ("fixture_joint_pos", rng.uniform(0, .1, 4))):
                cols[k].append(np.copy(v))
            pos = pos + 0.05 * act[:3]
    dt = {"episode": np.int32, "step": np.int32, "task_id": np.int16}
    arrays = {k: np.array(v, dt.get(k, np.float32)) for k, v in cols.items()}
    dataset.save(str(path), arrays, {"task_instructions": TASKS})
    return len(arrays["step"])


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    n1 = synthetic(d / "a.rsd.zst", 6, 25, 0)
    n2 = synthetic(d / "b.rsd.zst", 3, 20, 1)
    return d, n1, n2


def args(d, out, **kw):
    base = dict(data=f"{d / 'a.rsd.zst'}:1,{d / 'b.rsd.zst'}:3", out=str(out), steps=24,
                batch=16, warmup=5, hidden=64, ckpt_every=8, progress=False)
    base.update(kw)
    return train_bc.Args(**base)


def weights(out):
    with np.load(os.path.join(out, "policy", "weights.npz"), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    d = data[0]
    out = tmp_path_factory.mktemp("full") / "ckpt"
    assert train_bc.main(args(d, out)) == 0
    return out


def test_resume_identical(data, trained, tmp_path, capsys):
    d = data[0]
    out = tmp_path / "ckpt"
    assert train_bc.main(args(d, out, stop_at=13)) == 0         # interrupted mid-interval
    assert sorted(p.name for p in out.glob("state-*")) == ["state-00000013"]
    assert train_bc.main(args(d, out)) == 0                      # same command: resumes
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 24
    a, b = weights(trained), weights(out)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert (out / "loss.csv").read_text() == (trained / "loss.csv").read_text()
    assert (out / "loss.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(train_bc.cli.UserError, match="another configuration"):
        train_bc.main(args(d, out, lr=1e-3))


def test_fine_tune_from_checkpoint(data, trained, tmp_path):
    """--init starts from the given policy: its normalization is kept, its weights are the start,
    the run records which checkpoint it started from, and a mismatching size is refused."""
    d = data[0]
    out = tmp_path / "ft"
    base = pm.load(str(trained / "policy"))
    assert train_bc.main(args(d, out, init=str(trained / "policy"), steps=3, lr=1e-5, warmup=1,
                              data=f"{d / 'b.rsd.zst'}:1")) == 0
    ft = pm.load(str(out / "policy"))
    assert torch.equal(ft.obs_mean, base.obs_mean) and torch.equal(ft.act_std, base.act_std)
    assert ft.vocab == base.vocab
    assert ft.info["init"]["sha256"] and ft.info["init"]["path"] == str(trained / "policy")
    wb, wf = base.state_dict(), ft.state_dict()
    diffs = [float((wb[k] - wf[k]).abs().max()) for k in wb]
    assert 0 < max(diffs) < 1e-2              # a small step away from the start, not a fresh init
    with pytest.raises(train_bc.cli.UserError, match="do not match"):
        train_bc.main(args(d, tmp_path / "ft2", init=str(trained / "policy"), hidden=32))


def test_checkpoint_keeps_its_training_sets_oracle(data, trained, tmp_path):
    """A set made from simulator state (a renamed copy of SteerGen's bridges) is recorded as such in the
    checkpoint at training time, so the label survives the file being moved or deleted."""
    import steer_scores
    d = data[0]
    arrays, meta = dataset.load(str(d / "b.rsd.zst"))
    dataset.save(str(tmp_path / "renamed.rsd.zst"), arrays, {**meta, "options": {"source": "steergen"}})
    out = tmp_path / "ft"
    assert train_bc.main(args(d, out, init=str(trained / "policy"), steps=2, warmup=1,
                              data=f"{d / 'a.rsd.zst'}:1,{tmp_path / 'renamed.rsd.zst'}:1")) == 0
    sets = pm.load(str(out / "policy")).info["datasets"]
    assert "oracle" not in sets[0] and sets[1]["oracle"] == "simulator state"
    assert "oracle" not in json.dumps(pm.load(str(trained / "policy")).info["datasets"])
    (tmp_path / "renamed.rsd.zst").unlink()
    assert steer_scores.oracle_of(str(out / "policy")) == "simulator state"


def test_sample_shape_and_determinism(trained):
    pol = pm.load(str(trained / "policy"))
    feats = np.random.default_rng(0).normal(size=(3, pol.cfg.obs_dim)).astype(np.float32) * .1
    tok = pol.tokenize(TASKS[:3])
    x = pol.sample(feats, tok, n=5, seed=7)
    assert x.shape == (3, 5, 10, 7) and x.dtype == np.float32
    assert np.abs(x).max() <= 1.0
    assert np.array_equal(x, pol.sample(feats, tok, n=5, seed=7))
    assert not np.array_equal(x, pol.sample(feats, tok, n=5, seed=8))
    assert np.array_equal(pol.sample(feats, TASKS[:3], n=5, seed=7), x)   # strings accepted


def test_features_dataset_and_live_agree(data):
    arrays, _ = dataset.load(str(data[0] / "a.rsd.zst"))
    f = pm.features(arrays)
    assert f.shape == (data[1], 71)
    assert (f[:, 3] >= 0).all()                                  # canonical eef quaternion
    one = {k: arrays[k][4] for k in ("eef_pos", "eef_quat", "gripper_opening_m", "gripper_command",
                                     "object_pose", "fixture_pose", "fixture_joint_pos")}
    assert np.array_equal(pm.features(one)[0], f[4])


def test_features_from_observation_messages(data):
    from resteer import observation_t
    arrays, _ = dataset.load(str(data[0] / "a.rsd.zst"))
    msgs = []
    for i in (0, 7, 30):
        o = observation_t()
        o.n_objects, o.n_fixtures, o.n_fixture_joints = 4, 3, 4
        o.object_names, o.fixture_names, o.fixture_joint_names = ["o"] * 4, ["f"] * 3, ["j"] * 4
        o.eef_pos, o.eef_quat = arrays["eef_pos"][i].tolist(), arrays["eef_quat"][i].tolist()
        o.gripper_opening_m = float(arrays["gripper_opening_m"][i])
        o.gripper_command = float(arrays["gripper_command"][i])
        o.object_pose = arrays["object_pose"][i].tolist()
        o.fixture_pose = arrays["fixture_pose"][i].tolist()
        o.fixture_joint_pos = arrays["fixture_joint_pos"][i].tolist()
        msgs.append(observation_t.decode(o.encode()))
    assert np.array_equal(pm.features(pm.obs_batch(msgs)), pm.features(arrays)[[0, 7, 30]])


def test_unknown_instruction(trained):
    pol = pm.load(str(trained / "policy"))
    with pytest.raises(pm.UnknownInstruction) as e:
        pol.tokenize(["put the spoon on the plate"])
    msg = str(e.value)
    assert "'spoon'" in msg and TASKS[3] in msg
    with pytest.raises(pm.UnknownInstruction):
        pol.sample(np.zeros((1, 71), np.float32), ["fly away"], n=1)


def test_nan_features_error(trained):
    pol = pm.load(str(trained / "policy"))
    obs = {"eef_pos": [0.1, np.nan, 0.2], "eef_quat": [1, 0, 0, 0], "gripper_opening_m": 0.04,
           "gripper_command": -1.0,
           "object_pose": np.zeros((4, 7)), "fixture_pose": np.zeros((3, 7)),
           "fixture_joint_pos": np.zeros(4)}
    with pytest.raises(ValueError, match="non-finite eef_pos"):
        pm.features(obs)
    bad = np.zeros((2, 71), np.float32)
    bad[1, 5] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        pol.sample(bad, pol.tokenize(TASKS[:2]), n=2)


def test_cotraining_weights(data):
    n1, n2, w1, w2 = 150, 60, 1.0, 3.0
    p = train_bc.frame_probabilities([n1, n2], [w1, w2])
    assert np.allclose(p, [w1 / (w1 * n1 + w2 * n2), w2 / (w1 * n1 + w2 * n2)])
    assert np.isclose(p[0] * n1 + p[1] * n2, 1.0)
    s = train_bc.Sampler([{"frames": n1, "weight": w1}, {"frames": n2, "weight": w2}])
    idx = s(np.random.default_rng(0), 200_000)
    counts = np.bincount(idx, minlength=n1 + n2) / len(idx)
    assert np.isclose(counts[:n1].sum(), w1 * n1 / (w1 * n1 + w2 * n2), atol=0.005)
    assert abs(counts[:n1].mean() - p[0]) < 1e-4 and abs(counts[n1:].mean() - p[1]) < 1e-4
    assert (counts > 0).all()


def test_share_mix_draws_each_dataset_at_its_share_whatever_its_size():
    infos = [{"frames": 150, "weight": 0.5}, {"frames": 60, "weight": 0.2}, {"frames": 3000, "weight": 0.3}]
    train_bc.apply_mix(infos, "share")
    assert [d["weight"] for d in infos] == [0.5, 0.2, 0.3]          # the user's values stay recorded
    assert np.allclose([d["share"] for d in infos], [0.5, 0.2, 0.3])
    idx = train_bc.Sampler(infos)(np.random.default_rng(0), 200_000)
    got = np.bincount(np.searchsorted([150, 210, 3210], idx, side="right"), minlength=3) / len(idx)
    assert np.allclose(got, [0.5, 0.2, 0.3], atol=0.005)
    frame = [{"frames": 150, "weight": 0.5}]
    train_bc.apply_mix(frame, "frame")
    assert frame == [{"frames": 150, "weight": 0.5}]                # frame mode: nothing added


def test_chunk_padding():
    ci, pad = train_bc.chunk_index(np.array([0, 0, 0, 1, 1]), 4)
    assert ci.tolist()[1] == [1, 2, 2, 2] and pad.tolist()[1] == [False, False, True, True]
    assert ci.tolist()[3] == [3, 4, 4, 4]


def test_checkpoint_round_trip_and_corruption(trained, tmp_path):
    pol = pm.load(str(trained / "policy"))
    pol.save(str(tmp_path / "p"))
    pol2 = pm.load(str(tmp_path / "p"))
    feats = np.zeros((2, 71), np.float32)
    assert np.array_equal(pol.sample(feats, TASKS[:2], 3, seed=1),
                          pol2.sample(feats, TASKS[:2], 3, seed=1))
    cfg = json.loads((tmp_path / "p" / "config.json").read_text())
    assert cfg["vocab"] == pm.build_vocab(TASKS) and cfg["info"]["datasets"][0]["sha256"]
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())   # no temp leftovers
    with pytest.raises(pm.CheckpointError, match="no config.json"):
        pm.load(str(tmp_path / "missing"))
    w = tmp_path / "p" / "weights.npz"
    w.write_bytes(w.read_bytes()[:-10])
    with pytest.raises(pm.CheckpointError, match="sha256"):
        pm.load(str(tmp_path / "p"))
    cfg["format_version"] = 99
    (tmp_path / "p" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(pm.CheckpointError, match="version 99"):
        pm.load(str(tmp_path / "p"))


def test_action_normalization(data, trained, tmp_path):
    """The flow runs on per-dimension standardised actions; stats are saved and undone at sampling."""
    arrays, _ = dataset.load(str(data[0] / "a.rsd.zst"))
    pol = pm.load(str(trained / "policy"))
    cfg = json.loads((trained / "policy" / "config.json").read_text())
    std = np.asarray(cfg["norm"]["act_std"])
    assert len(cfg["norm"]["act_mean"]) == 7 and (std >= pm.ACT_STD_FLOOR * (1 - 1e-6)).all()
    assert np.allclose(pol.act_mean.numpy(), cfg["norm"]["act_mean"])
    chunk = np.tile(arrays["action"][:10].reshape(1, 70), (2, 1)).astype(np.float32)
    import torch
    z = pol.normalize_actions(torch.from_numpy(chunk)).numpy().reshape(2, 10, 7)
    assert np.allclose(z * pol.act_std.numpy() + pol.act_mean.numpy(), chunk.reshape(2, 10, 7), atol=1e-5)
    # zero noise and a zero velocity field give exactly the un-normalised mean action
    with torch.no_grad():
        pol.out.weight.zero_()
        pol.out.bias.zero_()
    x = pol.sample(np.zeros((1, 71), np.float32), TASKS[:1], n=1,
                   noise=torch.zeros(1, 1, 70))
    assert np.allclose(x[0, 0], np.clip(pol.act_mean.numpy(), -1, 1)[None].repeat(10, 0), atol=1e-6)
    # a checkpoint without action stats (older format) loads as the identity normalisation
    del cfg["norm"]["act_mean"], cfg["norm"]["act_std"]
    old = pm.FlowPolicy(pm.ModelConfig(**cfg["model"]), cfg["vocab"], cfg["instructions"],
                        cfg["norm"]["obs_mean"], cfg["norm"]["obs_std"])
    assert np.array_equal(old.act_mean.numpy(), np.zeros(7)) and np.array_equal(old.act_std.numpy(), np.ones(7))
    # --no-act-norm trains without normalisation
    out = tmp_path / "nonorm"
    assert train_bc.main(args(data[0], out, act_norm=False, steps=4)) == 0
    c2 = json.loads((out / "policy" / "config.json").read_text())
    assert c2["norm"]["act_mean"] == [0.0] * 7 and c2["norm"]["act_std"] == [1.0] * 7


def test_optional_joint_velocity_features(data, trained):
    arrays, _ = dataset.load(str(data[0] / "a.rsd.zst"))
    obs = {k: arrays[k][:5] for k in pm.FEATURE_KEYS}
    base = pm.features(obs)
    jv = np.random.default_rng(0).normal(size=(5, 7))
    wide = pm.features(dict(obs, joint_vel=jv))
    assert wide.shape == (5, 78) and np.array_equal(wide[:, :71], base)
    assert np.allclose(wide[:, 71:], jv)
    assert np.array_equal(pm.features(dict(obs, joint_vel=jv), optional=False), base)
    pol = pm.load(str(trained / "policy"))          # a 71-feature policy ignores trailing columns
    assert np.array_equal(pol.sample(wide, TASKS[:5], 2, seed=3), pol.sample(base, TASKS[:5], 2, seed=3))
