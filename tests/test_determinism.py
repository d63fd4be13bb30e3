"""Same seed + same actions -> bitwise-identical observations, whatever the
env count and thread count; a state saved from an observation and restored
with set-state continues identically."""
import numpy as np
from conftest import TASKS, bus_url, client, sim_daemon

STEPS = 40


def actions_for(step):
    """A fixed, varied action sequence (a deterministic function of the step)."""
    r = np.random.default_rng(step)
    a = np.clip(r.normal(0, 0.4, size=(5, 7)), -1, 1)
    a[:, 6] = 1.0 if (step // 20) % 2 else -1.0
    return a


def fingerprint(o):
    return (o.step, o.instruction, tuple(o.task_success), tuple(o.eef_pos), tuple(o.eef_quat),
            tuple(map(tuple, o.object_pose)), tuple(o.fixture_joint_pos), o.state.time_s,
            tuple(o.state.qpos), tuple(o.state.qvel), tuple(o.state.qacc_warmstart), tuple(o.state.ctrl))


def rollout(sim, env, seed, steps=STEPS, first=None):
    o = first or sim.reset(env, seed=seed, instruction=TASKS[3], step_limit=200)
    trace = [fingerprint(o)]
    while o.step < steps:
        o = sim.act(o, actions_for(o.step))
        trace.append(fingerprint(o))
    return trace, o


def test_same_seed_same_observations_across_env_and_thread_counts():
    traces = []
    for envs, threads, env in [(1, 1, 0), (4, 2, 3), (3, 1, 1)]:
        url = bus_url()
        with sim_daemon(url, "--envs", envs, "--threads", threads):
            sim = client(url)
            # keep the other envs busy so they step in the same batches
            others = [sim.reset(e, seed=100 + e, instruction=TASKS[0], step_limit=500)
                      for e in range(envs) if e != env]
            for o in others:
                sim.send_chunk(o, np.zeros((10, 7)), 10)
            traces.append(rollout(sim, env, seed=7)[0])
    assert traces[0] == traces[1] == traces[2]
    assert len(traces[0]) == STEPS // 5 + 1


def test_different_seeds_give_different_layouts(url):
    with sim_daemon(url):
        sim = client(url)
        a = sim.reset(0, seed=1, instruction=TASKS[3])
        b = sim.reset(0, seed=2, instruction=TASKS[3])
        c = sim.reset(0, seed=1, instruction=TASKS[3], episode_id=99)
    assert a.object_pose != b.object_pose
    assert a.object_pose == c.object_pose and a.fixture_pose == c.fixture_pose


def test_set_state_continues_identically(url):
    with sim_daemon(url, "--envs", 2, "--threads", 2):
        sim = client(url)
        trace, _ = rollout(sim, 0, seed=5, steps=60)
        # replay from the saved state of step 20 on env 1
        o20 = sim.reset(0, seed=5, instruction=TASKS[3], step_limit=200, episode_id=50)
        while o20.step < 20:
            o20 = sim.act(o20, actions_for(o20.step))
        restored = sim.set_state(1, o20.state, step=20, instruction=TASKS[3], step_limit=200,
                                 episode_id=51)
        assert fingerprint(restored) == fingerprint(o20) == trace[4]
        trace2, _ = rollout(sim, 1, seed=None, steps=60, first=restored)
    assert trace2 == trace[4:]


def test_set_state_keeps_every_bit_of_the_state(url):
    """Restoring must not touch the state it restores: MuJoCo 2.2's kinematics re-normalizes the
    free-joint quaternions in qpos in place, which changed their last bits (and then the rollout)."""
    with sim_daemon(url):
        sim = client(url)
        o = sim.reset(0, seed=5, instruction=TASKS[3], step_limit=200)
        s = o.state
        qpos = list(s.qpos)
        # nudge the 4 objects' free-joint quaternions off unit length by an ulp (the last 4 x 7 qpos)
        for adr in range(len(qpos) - 28 + 3, len(qpos), 7):
            for k in range(4):
                qpos[adr + k] *= 1 + 3e-16
        s.qpos = qpos
        restored = sim.set_state(0, s, step=0, instruction=TASKS[3], step_limit=200, episode_id=77)
    assert list(restored.state.qpos) == qpos
    assert list(restored.state.qacc_warmstart) == list(s.qacc_warmstart)
