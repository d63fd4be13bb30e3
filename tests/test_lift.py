"""--lift-steps: after a switch the policy process first sends a fixed lift, then the policy's chunks."""
import numpy as np
import pytest

import serve_policy as sp
from cli import UserError
from resteer import action_chunk_t, observation_t


class Bus:
    def __init__(self):
        self.sent = []

    def publish(self, ch, msg):
        self.sent.append((ch, msg))


class Backend:
    action_space = action_chunk_t.EEF_DELTA

    def __init__(self):
        self.asked = []

    def chunks(self, obs, seeds):
        self.asked += [o.step for o in obs]
        return np.full((len(obs), 10, 7), 0.1)


def obs(step, instruction_step, instruction="put the bowl on the plate"):
    o = observation_t()
    o.sim_id, o.env_id, o.episode_id, o.layout_seed = "sim", 0, 7, 7
    o.step, o.instruction_step, o.instruction = step, instruction_step, instruction
    return o


def served(args, observations):
    bus, backend = Bus(), Backend()
    srv = sp.Server(args, bus, backend)
    for o in observations:
        srv.pending[(o.sim_id, o.env_id, o.episode_id, o.step)] = (o, 0.0)
    srv.flush()
    return {m.obs_step: m for _, m in bus.sent}, backend.asked


def test_lift_after_a_switch_then_the_policy():
    args = sp.Args(lift_steps=8, n_execute=5)
    out, asked = served(args, [obs(0, 0), obs(20, 20), obs(28, 20)])
    lift = out[20]
    assert (lift.horizon, lift.dim, lift.n_execute) == (8, 7, 8)          # all 8 steps executed
    assert np.allclose(lift.actions, [sp.LIFT_ACTION] * 8)                 # up, gripper open
    assert sp.LIFT_ACTION[2] > 0 and sp.LIFT_ACTION[6] == -1.0
    assert sorted(asked) == [0, 28]                                        # the policy: before, and after the lift
    assert (out[0].n_execute, out[28].n_execute) == (5, 5)
    off, asked = served(sp.Args(n_execute=5), [obs(20, 20)])               # off: the policy answers the switch
    assert asked == [20] and off[20].horizon == 10


def test_lift_is_announced_and_bounded(tmp_path):
    base = sp.policy_info(sp.Args(checkpoint="ckpt/base/policy"))
    lifted = sp.policy_info(sp.Args(checkpoint="ckpt/base/policy", lift_steps=8))
    assert lifted.checkpoint == base.checkpoint + ' {"lift_steps":8}'     # evaluations record it
    assert lifted.weights_sha256 == base.weights_sha256
    with pytest.raises(UserError, match="--lift-steps must be in"):
        sp.Args(lift_steps=sp.LIFT_STEPS_MAX + 1).check()


def test_the_announced_lift_is_read_back():
    from eval_provenance import lift_of
    import steer_scores
    assert lift_of('ckpt/a/policy {"lift_steps":8}') == ("ckpt/a/policy", 8)
    assert lift_of("ckpt/a/policy") == ("ckpt/a/policy", 0)
    assert lift_of('mod.py:Cls {"alpha":1}') == ('mod.py:Cls {"alpha":1}', 0)   # a --policy's own keyword arguments
    summary = {"provenance": {"policy": {"checkpoint": 'ckpt/a/policy {"lift_steps":8}'}}}
    assert steer_scores.checkpoint_of(summary) == "ckpt/a/policy"
