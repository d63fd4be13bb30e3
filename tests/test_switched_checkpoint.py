"""--switched-checkpoint: one checkpoint answers until an episode's instruction changes, another from then on;
evaluations and the results index record (and check) both."""
import json
import shutil

import numpy as np
import pytest

import cli
import results_index
import serve_policy as sp
from cli import UserError
from eval_provenance import lift_of, serving_of, switched_of
from resteer import action_chunk_t, action_sample_request_t, observation_t
from test_lift import Bus   # records what the server publishes

BASE, AFTER = "ckpt/base/policy", "ckpt/resteer_conv_w4_s0/policy"


class Backend:
    action_space = action_chunk_t.EEF_DELTA

    def __init__(self, value):
        self.value, self.asked, self.sampled = value, [], 0

    def chunks(self, obs, seeds):
        self.asked += [o.step for o in obs]
        return np.full((len(obs), 10, 7), self.value)

    def samples(self, o, instructions, n, seed):
        self.sampled += 1
        return np.full((len(instructions), n, 10, 7), self.value)


def obs(step, instruction_step, env=0):
    o = observation_t()
    o.sim_id, o.env_id, o.episode_id, o.layout_seed = "sim", env, 7 + env, 7 + env
    o.step, o.instruction_step, o.instruction = step, instruction_step, "put the bowl on the plate"
    return o


def served(args, observations):
    bus, first, after = Bus(), Backend(0.1), Backend(0.2)
    srv = sp.Server(args, bus, first, after)
    for o in observations:
        srv.pending[(o.sim_id, o.env_id, o.episode_id)] = (o, 0.0)
    srv.flush()
    return {(m.env_id, m.obs_step): m for _, m in bus.sent}, first, after, srv


def test_the_switched_checkpoint_answers_only_after_a_switch():
    out, first, after, _ = served(sp.Args(n_execute=5), [obs(0, 0, 0), obs(30, 0, 1), obs(20, 20, 2), obs(45, 20, 3)])
    assert sorted(first.asked) == [0, 30] and sorted(after.asked) == [20, 45]   # never switched / switched
    assert np.allclose(out[(0, 0)].actions, 0.1) and np.allclose(out[(1, 30)].actions, 0.1)
    assert np.allclose(out[(2, 20)].actions, 0.2) and np.allclose(out[(3, 45)].actions, 0.2)
    out, first, after, _ = served(sp.Args(n_execute=5, lift_steps=8), [obs(20, 20, 0), obs(28, 20, 1)])
    assert np.allclose(out[(0, 20)].actions, [sp.LIFT_ACTION] * 8)        # the switch itself: the lift
    assert first.asked == [] and after.asked == [28]                      # then the switched checkpoint
    _, first, after, srv = served(sp.Args(), [])
    for step, want in ((0, first), (20, after)):                           # CMI samples: the one that would act
        r = action_sample_request_t()
        r.request_id, r.requester, r.n_instructions, r.instructions, r.n_samples, r.seed = 1, "t", 1, ["x"], 2, 0
        r.observation = obs(step, step)
        srv.answer(r)
        assert want.sampled == 1 and srv.bus.sent[-1][1].error == ""


def test_the_switched_checkpoint_is_announced_read_back_and_refused_where_it_cannot_serve():
    m = sp.policy_info(sp.Args(checkpoint=BASE, switched_checkpoint=AFTER, lift_steps=8))
    assert m.weights_sha256 == cli.weights_sha256(BASE)
    path, opts = serving_of(m.checkpoint)
    assert path == BASE and opts == {"lift_steps": 8, "switched_checkpoint": AFTER,
                                     "switched_sha256": cli.weights_sha256(AFTER)}
    assert lift_of(m.checkpoint) == (BASE, 8) and switched_of(m.checkpoint) == (AFTER, cli.weights_sha256(AFTER))
    assert switched_of(BASE + ' {"lift_steps":8}') == ("", "") and serving_of('m.py:C {"alpha":1}')[1] == {}
    with pytest.raises(UserError, match="--switched-checkpoint goes with a local"):
        sp.Args(backend="openpi", switched_checkpoint=AFTER).check()
    with pytest.raises(UserError, match="--switched-checkpoint"):
        sp.Args(checkpoint=BASE, switched_checkpoint="ckpt/no_such").check()
    with pytest.raises(UserError, match="another action space"):      # an 8-dim joint-velocity policy
        sp.main(sp.Args(checkpoint=BASE, switched_checkpoint="ckpt/droid/policy", lcm_url="memq://", run_s=0.1))


def test_the_results_index_records_and_checks_the_switched_checkpoint(tmp_path, monkeypatch, capsys):
    root = results_index.ROOT
    (tmp_path / "ckpt").symlink_to(root / "ckpt")
    src = tmp_path / "runs" / "gate"
    src.mkdir(parents=True)
    s = json.loads((root / "docs/results/quick/base_lift8/summary.json").read_text())
    s["provenance"]["policy"]["checkpoint"] = sp.policy_info(
        sp.Args(checkpoint=BASE, switched_checkpoint=AFTER, lift_steps=8)).checkpoint
    (src / "summary.json").write_text(json.dumps(s))
    (src / "rollouts.jsonl").write_bytes(
        __import__("zstandard").ZstdDecompressor().decompress(
            (root / "docs/results/quick/base_lift8/rollouts.jsonl.zst").read_bytes(), max_output_size=1 << 30))
    monkeypatch.setattr(results_index, "ROOT", tmp_path)
    monkeypatch.setattr(results_index, "INDEX", tmp_path / "docs" / "results" / "index.json")
    assert results_index.main(["add", str(src), "--label", "gate", "--method", "m"]) == 0
    e = results_index.load()["results"][0]
    assert (e["checkpoint"], e["lift_steps"], e["switched_checkpoint"]) == (BASE, 8, AFTER)
    assert e["switched_sha256"] == cli.weights_sha256(AFTER)
    assert e["oracle"] and e["oracle_reason"] == "simulator state"     # the base has none: the switched one's
    assert f"after a switch `{AFTER}`" in results_index.table(results_index.load())
    assert results_index.main(["check"]) == 0
    index = results_index.load()
    index["results"][0]["switched_sha256"] = "0" * 64                   # the check can fail
    results_index.INDEX.write_text(json.dumps(index))
    assert results_index.main(["check"]) == 1
    shutil.rmtree(tmp_path / "docs")
    s["provenance"]["policy"]["checkpoint"] = BASE + ' {"switched_checkpoint":"ckpt/nope","switched_sha256":"ab"}'
    (src / "summary.json").write_text(json.dumps(s))
    assert results_index.main(["add", str(src), "--label", "gate", "--method", "m"]) == 1
    assert "its switched checkpoint ckpt/nope is not here" in capsys.readouterr().err
