"""Every kind of bad input to a running daemon: one stderr line and one
REJECTED_INPUT event each, no crash, and the env is left exactly as it was."""
import math

import numpy as np
from conftest import TASKS, client, sim_daemon

from resteer import action_chunk_t, instruction_t, physics_state_t, sim_command_t
from simbus import ACTION, INSTRUCTION, SIM_CMD, now_us

ZERO = [[0, 0, 0, 0, 0, 0, -1]] * 5


def chunk(o, actions=ZERO, **over):
    a = action_chunk_t()
    a.utime = now_us()
    a.sim_id, a.env_id, a.episode_id, a.obs_step = o.sim_id, o.env_id, o.episode_id, o.step
    a.instruction = o.instruction
    a.action_space = action_chunk_t.EEF_DELTA
    a.actions = [list(map(float, r)) for r in actions]
    a.horizon, a.dim, a.n_execute = len(actions), len(actions[0]), len(actions)
    for k, v in over.items():
        setattr(a, k, v)
    return a


def command(sim_id, **over):
    c = sim_command_t()
    c.utime, c.sim_id, c.env_id, c.request_id = now_us(), sim_id, 0, 77
    c.command, c.episode_id, c.instruction, c.step_limit = sim_command_t.RESET, 5, TASKS[3], 50
    c.warmup_steps, c.layout_seed = 10, 1
    c.state = physics_state_t()
    for k, v in over.items():
        setattr(c, k, v)
    return c


def run_reference(url, n_chunks):
    with sim_daemon(url):
        sim = client(url)
        o = sim.reset(0, seed=11, instruction=TASKS[3], step_limit=100)
        for _ in range(n_chunks):
            o = sim.act(o, ZERO)
        return np.array(o.state.qpos), o.step


def test_every_bad_input_is_rejected_and_changes_nothing(url):
    with sim_daemon(url, "--envs", 2) as d:
        sim = client(url)
        o = sim.reset(0, seed=11, instruction=TASKS[3], step_limit=100)
        o = sim.act(o, ZERO)
        before = (o.step, np.array(o.state.qpos))
        n_err_before = len(d.stderr_lines())
        good = chunk(o).encode()
        st = o.state
        bad_state = physics_state_t()
        bad_state.nq = 3
        bad_state.qpos = [0.0] * 3
        nan_state = physics_state_t.decode(st.encode())
        nan_state.qpos = list(nan_state.qpos)
        nan_state.qpos[0] = math.nan
        bad_msgs = [
            (ACTION, instruction_t().encode()),                          # wrong type
            (ACTION, good[: len(good) // 2]),                            # truncated
            (ACTION, b"\x00garbage"),                                    # garbage
            (ACTION, chunk(o, [[math.nan] * 7] * 5).encode()),           # NaN
            (ACTION, chunk(o, [[math.inf] + [0] * 6] * 5).encode()),     # inf
            (ACTION, chunk(o, [[1.5] + [0] * 6] * 5).encode()),          # out of range
            (ACTION, chunk(o, [[0] * 6] * 5).encode()),                  # wrong size
            (ACTION, chunk(o, n_execute=0).encode()),                    # n_execute
            (ACTION, chunk(o, action_space=1).encode()),                 # wrong action space
            (ACTION, chunk(o, env_id=99).encode()),                      # no such env
            (ACTION, chunk(o, obs_step=o.step + 3).encode()),            # future step
            (SIM_CMD, command(d.sim_id, env_id=99).encode()),            # no such env
            (SIM_CMD, command(d.sim_id, scene="kitchen_xl").encode()),   # unknown scene
            (SIM_CMD, command(d.sim_id, instruction="dance").encode()),  # unknown task
            (SIM_CMD, command(d.sim_id, stop_on_success="fly").encode()),
            (SIM_CMD, command(d.sim_id, step_limit=0).encode()),
            (SIM_CMD, command(d.sim_id, warmup_steps=-1).encode()),
            (SIM_CMD, command(d.sim_id, command=42).encode()),           # unknown command
            (SIM_CMD, command(d.sim_id, command=sim_command_t.SET_STATE, state=bad_state).encode()),
            (SIM_CMD, command(d.sim_id, command=sim_command_t.SET_STATE, state=nan_state).encode()),
            (SIM_CMD, good),                                             # wrong type
            (INSTRUCTION, b"\x01\x02\x03"),                              # garbage
        ]
        ins = instruction_t()
        ins.utime, ins.sim_id, ins.env_id, ins.episode_id = now_us(), d.sim_id, 0, -1
        ins.text, ins.apply_at_step, ins.source = "fly to the moon", -1, 0
        bad_msgs.append((INSTRUCTION, ins.encode()))                     # unknown instruction
        ins2 = instruction_t.decode(ins.encode())
        ins2.text, ins2.env_id = TASKS[0], 99
        bad_msgs.append((INSTRUCTION, ins2.encode()))                    # no such env
        ins3 = instruction_t.decode(ins2.encode())
        ins3.env_id, ins3.apply_at_step = 0, 0
        bad_msgs.append((INSTRUCTION, ins3.encode()))                    # step already passed
        ins4 = instruction_t.decode(ins3.encode())
        ins4.env_id, ins4.apply_at_step = 1, -1
        bad_msgs.append((INSTRUCTION, ins4.encode()))                    # env 1 not running

        n_events_before = len(sim.events)
        for ch, data in bad_msgs:
            sim.bus.lc.publish(ch, data)
        rejected = lambda: [e for e in sim.events[n_events_before:] if e.type == e.REJECTED_INPUT]
        sim.wait(lambda: len(rejected()) >= len(bad_msgs), "rejections", timeout_s=10)
        sim.wait_info()
        assert d.proc.poll() is None, "daemon died"
        assert len(rejected()) == len(bad_msgs), [e.message for e in rejected()]
        lines = d.stderr_lines()[n_err_before:]
        assert len([ln for ln in lines if "rejected" in ln]) == len(bad_msgs), lines
        # nothing changed: the env is still waiting at the same step with the same state
        now = sim.obs[0]
        assert now.step == before[0] and np.array_equal(np.array(now.state.qpos), before[1])
        o = sim.act(now, ZERO)
        qpos_after, step_after = np.array(o.state.qpos), o.step
    ref_qpos, ref_step = run_reference(url, 2)
    assert step_after == ref_step and np.array_equal(qpos_after, ref_qpos)
