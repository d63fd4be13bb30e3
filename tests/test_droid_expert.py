"""The droid_kitchen scripted experts (tools/waypoints_droid.py) through tools/expert.py and the real
daemon: JOINT_VELOCITY chunks of 8 values, each task solved, randomized episodes reproducible from their
seeds, a switch restarting the script from the current state, and the paper's chained sequence
(docs/droid_chain.json through tools/inject.py --schedule) making the 4 predicates true in order.

    unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' sh \
        .venv/bin/python -m pytest -q tests/test_droid_expert.py
"""
import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT, bus_url, client, sim_daemon

import waypoints_droid
from expert import Expert
from panda import RESET_JOINTS_RAD
from simbus import ACTION, OBS

from resteer import action_chunk_t, observation_t

SCENE = ("--scene", "droid_kitchen")
TASKS = list(waypoints_droid.TASKS.values())


def drive(sim, expert, o, sent=None):
    """Answer o's env with the expert until its episode is over (lock-step); returns the last observation."""
    while not o.episode_over:
        c = expert.chunk_for(o)
        assert c is not None, (o.step, o.instruction)
        if sent is not None:
            sent.append(c)
        sim.bus.publish(ACTION, c)
        env, ep, step = o.env_id, o.episode_id, o.step
        o = sim.wait(lambda: (n := sim.obs.get(env)) is not None and n.episode_id == ep and n.step > step and
                     (n.queued_actions == 0 or n.episode_over) and n, "the next step")
    return o


@pytest.mark.parametrize("k", range(4), ids=["oven", "drawer", "sink", "shelf"])
def test_expert_solves_each_task_with_joint_velocity_chunks(url, k):
    with sim_daemon(url, *SCENE):
        sim = client(url)
        for seed, randomize in ((11, False), (12, True)):
            sent = []
            o = sim.reset(0, seed=seed, instruction=TASKS[k], step_limit=300, stop_on_success=TASKS[k])
            o = drive(sim, Expert(randomize=randomize), o, sent)
            assert o.task_success[k] and o.step < 250, (seed, o.step, list(o.task_success))
            assert all(c.action_space == action_chunk_t.JOINT_VELOCITY and c.dim == 8 and c.horizon == 1
                       for c in sent)
            a = np.array([c.actions[0] for c in sent])
            assert np.abs(a[:, :7]).max() <= 1 and set(np.round(a[:, 7], 6)) <= {0.0, 1.0}
            assert np.abs(a[:, :7]).max() > 0.3                 # it really moves the joints


def test_randomized_episodes_are_reproducible_and_varied(url):
    with sim_daemon(url, *SCENE):
        sim = client(url)
        runs = []
        for expert_seed in (0, 0, 1):
            sent = []
            o = sim.reset(0, seed=5, instruction=TASKS[0], step_limit=40)
            drive(sim, Expert(randomize=True, seed=expert_seed), o, sent)
            runs.append(np.array([c.actions[0] for c in sent]))
            sent = []
            o = sim.reset(0, seed=5, instruction=TASKS[0], step_limit=40)
            drive(sim, Expert(randomize=False), o, sent)
            runs.append(np.array([c.actions[0] for c in sent]))
    assert np.array_equal(runs[0], runs[2])                     # same seeds, same demo
    assert np.array_equal(runs[1], runs[3]) and np.array_equal(runs[1], runs[5])   # nominal: deterministic
    assert np.abs(runs[0] - runs[4]).max() > 0.05               # another expert seed, another demo
    assert np.abs(runs[0] - runs[1]).max() > 0.05               # randomized differs from nominal


def test_switch_restarts_the_script_from_the_current_state(url):
    """Bowl carried toward the sink, switched to the shelf mid-carry: the bowl ends on the shelf."""
    with sim_daemon(url, *SCENE):
        sim = client(url)
        o = sim.reset(0, seed=4, instruction=TASKS[2], step_limit=300, stop_on_success=TASKS[3])
        sim.instruct(TASKS[3], env=0, apply_at_step=45, episode_id=o.episode_id)
        o = drive(sim, Expert(), o)
        assert o.task_success[3] and not o.task_success[2] and o.instruction_step == 45, list(o.task_success)
        assert np.abs(np.array(o.joint_pos) - RESET_JOINTS_RAD).max() > 0.1


def test_chained_sequence_by_schedule_makes_the_4_predicates_true_in_order(url, tmp_path):
    """close the oven -> tea bag in the drawer -> bowl in the sink -> bowl on the shelf, each switch sent
    by tools/inject.py --schedule when the previous task's predicate holds; tools/expert.py drives."""
    with sim_daemon(url, *SCENE, "--info-hz", 10):
        sim = client(url)
        exp = subprocess.Popen([sys.executable, str(ROOT / "tools" / "expert.py"), "--lcm-url", url],
                               stderr=subprocess.DEVNULL)
        inj = subprocess.Popen([sys.executable, str(ROOT / "tools" / "inject.py"), "--schedule",
                                str(ROOT / "docs" / "droid_chain.json"), "--lcm-url", url, "--sim-id", "test-sim",
                                "--env", "0", "--timeout-s", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
        try:
            assert "inject: following" in inj.stderr.readline()
            first = {}
            sim.bus.subscribe(OBS, observation_t, lambda ch, m: m.env_id == 0 and [
                first.setdefault(j, m.step) for j in range(4) if m.task_success[j]])
            o = sim.reset(0, seed=2, instruction=TASKS[0], step_limit=500, stop_on_success=TASKS[3])
            o = sim.wait(lambda: (n := sim.obs.get(0)) is not None and n.episode_over and n, "the chain", 60)
            out, err = inj.communicate(timeout=20)
        finally:
            for p in (exp, inj):
                p.kill()
                p.wait()
    assert inj.returncode == 0, err
    fired = [json.loads(line) for line in out.splitlines()]
    assert [f["instruction"] for f in fired] == TASKS[1:]
    assert o.task_success[3] and o.instruction == TASKS[3]
    assert first[0] < first[1] < first[2] < first[3], first                  # the predicates, in order
    for f, j in zip(fired, range(3)):    # each switch at (or 1-2 steps after) the step the predicate held
        assert f["trigger_step"] == first[j] and 0 <= f["step"] - first[j] <= 2, (f, first)
    print("chain:", first, [f["step"] for f in fired], o.step)


def test_droid_demos_to_dataset_to_policy_with_8d_actions(tmp_path):
    """collect_demos --scene droid_kitchen -> log_to_dataset (7 joint velocities + gripper position) ->
    train_bc (action_dim 8, joint positions observed) -> serve_policy's backend answers JOINT_VELOCITY."""
    import dataset
    from serve_policy import LocalBackend
    py, tools = sys.executable, ROOT / "tools"
    r = subprocess.run([py, str(tools / "collect_demos.py"), "--scene", "droid_kitchen", "--per-task", "1",
                        "--envs", "4", "--threads", "1", "--out", str(tmp_path / "demos")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.count("| 1 | 1 | - |") == 4, r.stdout + r.stderr
    subprocess.run([py, str(tools / "log_to_dataset.py"), str(tmp_path / "demos"), "--out",
                    str(tmp_path / "d.rsd.zst")], check=True, capture_output=True, timeout=60)
    a, meta = dataset.load(str(tmp_path / "d.rsd.zst"))
    assert a["action"].shape[1] == 8 and set(np.unique(a["action"][:, 7])) == {0.0, 1.0}
    assert np.abs(a["action"][:, :7]).max() <= 1 and np.abs(a["action"][:, :7]).max() > 0.3
    first = a["episode"] == a["episode"][0]                      # the first frames' joints follow the actions
    dq = np.diff(a["joint_pos"][first], axis=0) / 0.2
    assert np.abs(dq - a["action"][first][:-1, :7]).mean() < 0.05
    subprocess.run([py, str(tools / "train_bc.py"), "--data", str(tmp_path / "d.rsd.zst"), "--out",
                    str(tmp_path / "ckpt"), "--steps", "30", "--no-progress"], check=True, capture_output=True,
                   timeout=120)
    backend = LocalBackend(str(tmp_path / "ckpt" / "policy"), threads=1)
    assert backend.model.cfg.action_dim == 8 and backend.model.cfg.joint_pos
    assert backend.action_space == action_chunk_t.JOINT_VELOCITY
    with sim_daemon(url := bus_url(), *SCENE):
        sim = client(url)
        o = sim.reset(0, seed=3, instruction=TASKS[1])
        c = backend.chunks([o], [0])
        assert c.shape == (1, 10, 8) and np.abs(c).max() <= 1
        o2 = sim.act(o, c[0], 5)                                 # the sim accepts it
        assert o2.step == 5 and np.abs(np.array(o2.joint_pos) - o.joint_pos).max() > 1e-4
