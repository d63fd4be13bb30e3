"""CMI estimators against mixtures with known I(A;L); the scorer from a log, a replay and live.

    cd /work/main && unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' \
        sh .venv/bin/python -m pytest -q tests/test_cmi.py
"""
import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import cmi
from bench import cmi_bias as cb
import cmi_estimators as ce
import lcmlog
from conftest import TASKS, bus_url

ROOT = Path(__file__).resolve().parents[1]

SEEDS = (0, 1, 2)


# ---------------------------------------------------------------------------- estimators
@pytest.mark.parametrize("case", list(cb.CASES))
def test_default_estimator_within_0p2_nats_of_truth(case):
    means, stds, exact = cb.CASES[case]
    truth = cb.truth(means, stds)
    if exact is not None:
        assert abs(truth - exact) < 0.01      # the Monte Carlo truth agrees with the analytic one
    for s in SEEDS:
        r = ce.estimate(cb.draw(means, stds, 32, s), "loo_shared")
        assert abs(r["cmi"] - truth) < 0.2, (case, s, r["cmi"], truth)
        assert 0 <= r["cmi"] <= math.log(10) + 1e-12
        assert np.isclose(r["cmi"], min(max(np.mean(r["cmi_per_instruction"]), 0), math.log(10)))
        assert np.isclose(r["cmi_normalized"], r["cmi"] / math.log(10))


def _paper_inline(x):
    """DESIGN.md's formula written out independently, float32."""
    x = np.asarray(x, np.float32)

    def H(a):
        n, d = a.shape
        h = np.float32(np.std(a, axis=0, ddof=1).mean()) * np.float32(n ** (-1.0 / (d + 4)))
        k = np.exp(-((a[:, None, :] - a[None, :, :]) ** 2).sum(-1) / (np.float32(2.0) * h ** 2))
        return -np.mean(np.log(k.mean(axis=1) + np.float32(1e-8)))
    hp = H(x.reshape(-1, x.shape[-1]))
    hl = np.mean([H(x[i]) for i in range(x.shape[0])])
    return max(0.0, float(hp - hl)), float(hp)


def test_paper_estimator_is_the_reference_formula_and_its_bias_has_the_documented_sign():
    vals = {}
    for case, (means, stds, _) in cb.CASES.items():
        x = cb.draw(means, stds, 32, 0)
        r = ce.estimate(x, "paper")
        want, hp = _paper_inline(x)
        assert abs(r["cmi"] - want) < 1e-6 and abs(r["H_pooled"] - hp) < 1e-6
        assert abs(r["cmi_normalized"] - want / hp) < 1e-6
        vals[case] = r["cmi"]
    print("paper estimator on the mixtures:", json.dumps(vals))
    # documented in docs/cmi.md: high for a language-blind policy, ~0 for a determined one
    assert vals["blind (all identical)"] > 1.0
    assert vals["determined (10 apart)"] < 0.05
    assert vals["blind (all identical)"] > vals["determined (10 apart)"]


def test_degenerate_samples_and_reducers():
    same = np.zeros((10, 32, 3))
    assert ce.estimate(same)["cmi"] == 0.0
    det = np.repeat(np.arange(10.0)[:, None, None], 32, 1) * np.ones((1, 1, 3))  # one point each
    assert np.isclose(ce.estimate(det)["cmi"], math.log(10))
    c = np.random.default_rng(0).uniform(-1, 1, (10, 32, 10, 7))
    assert np.allclose(ce.reduce(c, "endpoint"), c[..., :3].sum(2))
    assert ce.reduce(c, "endpoint_grip").shape == (10, 32, 4)
    assert np.allclose(ce.reduce(c, "endpoint_grip")[..., 3], c[..., 6].mean(2))
    assert np.array_equal(ce.reduce(c, "first_action"), c[:, :, 0])
    assert ce.reduce(c, "flat").shape == (10, 32, 70)
    with pytest.raises(ValueError):
        ce.reduce(c, "nope")


# ---------------------------------------------------------------------------- the scorer
def _obs(ep, step, task, instruction=None):
    from resteer import observation_t, physics_state_t
    rng = np.random.default_rng(1000 * ep + step)
    o = observation_t()
    o.utime, o.sim_id, o.env_id, o.episode_id = 1_000_000 + 50_000 * (21 * ep + step), "sim-a", ep % 2, 7 + ep
    o.scene, o.layout_seed, o.step, o.step_limit, o.episode_over = "libero_goal", 40 + ep, step, 300, False
    o.instruction, o.task_index = instruction or TASKS[task], task
    o.instruction_step, o.queued_actions = 0, (5 - step % 5) % 5
    o.last_action = rng.uniform(-1, 1, 7).tolist()
    o.n_joints, o.joint_pos, o.joint_vel = 7, rng.normal(size=7).tolist(), rng.normal(size=7).tolist()
    o.gripper_opening_m, o.gripper_command = 0.08 - 0.002 * step, -1.0
    o.eef_pos, o.eef_quat = [0.4 + 0.01 * step, 0.1 * ep, 0.3], [0.0, 1.0, 0.0, 0.0]
    o.n_objects, o.object_names = 4, ["bowl", "plate", "cream_cheese", "wine_bottle"]
    o.object_pose = np.c_[rng.uniform(-0.3, 0.3, (4, 3)), np.tile([1, 0, 0, 0], (4, 1))].tolist()
    o.n_fixtures, o.fixture_names = 3, ["cabinet", "stove", "wine_rack"]
    o.fixture_pose = np.c_[rng.uniform(-0.4, 0.4, (3, 3)), np.tile([0, 0, 0, 1], (3, 1))].tolist()
    o.n_fixture_joints = 4
    o.fixture_joint_names = ["top_drawer", "middle_drawer", "bottom_drawer", "stove_knob"]
    o.fixture_joint_pos = rng.uniform(0, 0.1, 4).tolist()
    o.n_tasks, o.task_success, o.first_success_step = 10, [False] * 10, [-1] * 10
    st = o.state = physics_state_t()
    st.utime, st.time_s = o.utime, 0.05 * step
    st.nq, st.qpos = 44, rng.normal(size=44).tolist()
    st.nv, st.qvel, st.qacc_warmstart = 40, [0.0] * 40, [0.0] * 40
    st.nu, st.ctrl, st.na, st.act = 9, [0.0] * 9, 0, []
    st.nmocap, st.mocap_pos, st.mocap_quat = 3, [[0.0] * 3] * 3, [[1.0, 0, 0, 0]] * 3
    return o


def _info():
    from resteer import sim_info_t
    i = sim_info_t()
    i.utime, i.sim_id, i.version, i.scene, i.mode = 1, "sim-a", "test", "libero_goal", 0
    i.control_hz, i.substeps, i.timestep_s, i.action_space = 20.0, 25, 0.002, 0
    i.n_tasks, i.task_names, i.task_instructions = 10, [f"t{k}" for k in range(10)], TASKS
    i.n_objects, i.object_names, i.n_fixture_joints, i.fixture_joint_names = 0, [], 0, []
    i.n_cameras, i.camera_names, i.nq, i.nv, i.nu, i.na, i.nmocap = 0, [], 44, 40, 9, 0, 3
    i.n_envs, i.env_status, i.env_episode_id, i.env_step = 0, [], [], []
    i.control_steps_total = i.rejected_messages = 0
    return i


def _events():
    """(utime, channel, bytes): sim info, 2 episodes x steps 0..20, one re-publish to ignore."""
    evs = [(999_000, "RESTEER_SIM_INFO", _info().encode())]
    for ep, task in ((0, 7), (1, 2)):
        for step in range(21):
            o = _obs(ep, step, task)
            evs.append((o.utime, "RESTEER_OBS", o.encode()))
            if step == 10:   # an instruction applied "now": same step re-published (must be ignored)
                r = _obs(ep, step, 4)
                evs.append((o.utime + 1, "RESTEER_OBS", r.encode()))
    return evs


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from policy import model as pm
    import torch
    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("cmi")
    cfg = pm.ModelConfig(hidden=64, obs_hidden=64, word_dim=16, lang_hidden=64, time_dim=16)
    pol = pm.FlowPolicy(cfg, pm.build_vocab(TASKS), TASKS, np.zeros(cfg.obs_dim), np.full(cfg.obs_dim, 0.2))
    pol.save(str(d / "ckpt"))
    log = d / "session.lcmlog"
    lcmlog.write(str(log), _events())
    return d, str(d / "ckpt"), str(log)


def _args(out, ckpt, **kw):
    base = dict(checkpoint=ckpt, steps="0:21:5", out=str(out), plots=False, idle_s=8.0, max_states=10,
                info_wait_s=3.0)
    base.update(kw)
    return cmi.Args(**base)


def _states(out):
    lines = [json.loads(x) for x in open(os.path.join(out, "cmi_states.jsonl"))]
    assert lines[0]["type"] == "header" and lines[0]["format_version"] == cmi.FORMAT_VERSION
    return {(r["sim_id"], r["env_id"], r["episode_id"], r["step"]): (r["source"], r["cmi_per_instruction"], r["cmi"])
            for r in lines[1:]}


def test_log_replay_and_live_give_identical_cmi(setup, capsys):
    d, ckpt, log = setup
    assert cmi.main(_args(d / "log", ckpt, log=log, plots=True)) == 0
    ref = _states(d / "log")
    assert len(ref) == 10 and {s for s, _, _ in ref.values()} == {7, 2}   # re-publish ignored
    out = capsys.readouterr().out
    assert "| source task |" in out
    summ = json.load(open(d / "log" / "cmi_summary.json"))
    assert summ["format_version"] == 1 and summ["config"]["instructions"] == TASKS
    assert summ["config"]["instructions_source"] == "sim_info"
    low = json.load(open(d / "log" / "low_cmi.json"))["tuples"]
    assert len(low) == 2 * math.ceil(0.5 * 5 * 9) and all(t["target"] != t["source"] for t in low)
    w = json.load(open(d / "log" / "weights.json"))
    assert len(w["cells"]) == 10 * 9 and np.isclose(sum(c["q"] for c in w["cells"]), 1.0)
    assert (d / "log" / "heatmap_grid.png").exists() and (d / "log" / "heatmap_sim-a_0_7.png").exists()

    # (c) replay: lcm-logplayer onto a private bus, the scorer listens
    url = bus_url()
    player = ROOT / ".venv" / "bin" / "lcm-logplayer"

    def play():
        time.sleep(1.0)
        subprocess.run([str(player), "-s", "5", "-l", url, log], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=60)
    t = threading.Thread(target=play)
    t.start()
    assert cmi.main(_args(d / "replay", ckpt, listen=True, lcm_url=url)) == 0
    t.join()
    assert _states(d / "replay") == ref

    # (a) live: observations published by this test (through the in-process sampler too)
    url = bus_url()

    def publish():
        from simbus import Bus
        bus = Bus(url)
        time.sleep(1.0)
        for _, ch, data in _events():
            bus.lc.publish(ch, data)
            time.sleep(0.005)
    t = threading.Thread(target=publish)
    t.start()
    assert cmi.main(_args(d / "live", ckpt, listen=True, lcm_url=url)) == 0
    t.join()
    assert _states(d / "live") == ref


def test_via_bus_sampling_matches_in_process(setup):
    d, ckpt, log = setup
    url = bus_url()
    env = dict(os.environ, PYTHONPATH=f"{ROOT}:{ROOT / 'tools'}:{ROOT / 'build' / 'lcmgen' / 'python'}")
    srv = subprocess.Popen([sys.executable, str(ROOT / "tools" / "serve_policy.py"), "--checkpoint", ckpt,
                            "--lcm-url", url, "--run-s", "120"], env=env, stderr=subprocess.PIPE, text=True)
    try:
        assert srv.stderr.readline().startswith(f"loaded checkpoint {ckpt}")   # which directory it loaded
        line = srv.stderr.readline()            # "policy: serving ..." once it is subscribed
        assert "serving" in line, line + srv.stderr.read()
        a = _args(d / "bus", "", log=log, via_bus=True, lcm_url=url, request_timeout_s=30.0)
        assert cmi.main(a) == 0
    finally:
        srv.kill()
        srv.wait()
    assert cmi.main(_args(d / "log2", ckpt, log=log)) == 0
    assert _states(d / "bus") == _states(d / "log2")


def test_via_bus_without_policy_is_one_clear_error(setup):
    d, ckpt, log = setup
    with pytest.raises(cmi.UserError, match="no reply to sample request"):
        cmi.main(_args(d / "nobody", "", log=log, via_bus=True, lcm_url=bus_url(), request_timeout_s=1.0))
