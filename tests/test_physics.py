"""Physics is real: the daemon, driven only through action chunks on the bus by
closed-loop waypoint scripts, picks and places the bowl, opens a drawer and
turns on the stove; nothing is true right after reset."""
import pytest
from conftest import TASKS, client, sim_daemon

import waypoints
from simbus import obs_dict


def run_script(sim, env, seed, task_name, max_steps=300):
    instruction = waypoints.TASKS[task_name]
    o = sim.reset(env, seed=seed, instruction=instruction, step_limit=max_steps)
    state = {}
    while not o.episode_over and not state.get("done"):
        o = sim.act(o, [waypoints.action(task_name, obs_dict(o), state)], 1)
    # let it settle a few steps with the gripper as the script left it
    for _ in range(10):
        if o.episode_over:
            break
        o = sim.act(o, [[0, 0, 0, 0, 0, 0, o.gripper_command]], 1)
    return o


@pytest.mark.parametrize("task_name", ["put_bowl_on_plate", "open_middle_drawer", "turn_on_stove"])
def test_scripted_task_turns_its_predicate_true(url, task_name):
    with sim_daemon(url) as d:
        sim = client(url)
        results = []
        for seed in (1, 2):
            o = run_script(sim, 0, seed, task_name)
            k = TASKS.index(waypoints.TASKS[task_name])
            results.append((o.task_success[k], o.first_success_step[k]))
        assert d.proc.poll() is None
    assert all(ok and step > 0 for ok, step in results), results


def test_no_predicate_true_after_reset_for_50_seeds(url):
    with sim_daemon(url, "--envs", 2, "--threads", 2):
        sim = client(url)
        for seed in range(50):
            o = sim.reset(seed % 2, seed=seed, instruction=TASKS[seed % 10])
            assert not any(o.task_success), (seed, list(o.task_success))
            assert all(s == -1 for s in o.first_success_step)
