"""SteerGen: waypoint counts, stage matching, CMI vs random selection sizes, a real bridge through
the daemon (restored bit-exactly, labelled with B), resume -> identical manifest and dataset."""
import json
import math

import numpy as np
import pytest
from conftest import bus_url, sim_daemon

import collect_demos
import dataset
import log_to_dataset
import bridge_plan
import steergen
from cli import UserError

Q0 = np.array([0.0, 1.0, 0.0, 0.0])           # gripper pointing down (wxyz)


def rot_z(q, ang):
    r = np.array([math.cos(ang / 2), 0, 0, math.sin(ang / 2)])   # world-frame rotation about z, then q
    w1, x1, y1, z1 = r
    w2, x2, y2, z2 = q
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def test_waypoint_counts_and_spacing():
    p0 = np.array([0.1, 0.0, 1.0])
    assert bridge_plan.n_waypoints(p0, Q0, p0 + [0.1, 0, 0], Q0) == 21             # 20 x 5 mm, both ends
    q1 = rot_z(Q0, 0.5)
    # quaternion distance |q1 - q2| = 2 sin(angle / 4): 0.5 rad -> 0.2494 -> 5 segments of 0.1 rad
    assert abs(bridge_plan.quat_dist(Q0, q1) - 2 * math.sin(0.125)) < 1e-12
    assert bridge_plan.n_waypoints(p0, Q0, p0, q1) == 6
    assert bridge_plan.n_waypoints(p0, Q0, p0 + [0.1, 0, 0], q1) == 21             # combined: the max
    assert bridge_plan.n_waypoints(p0, Q0, p0 + [0.01, 0, 0], q1) == 6
    assert bridge_plan.n_waypoints(p0, Q0, p0, Q0) == 2                            # no motion: both ends
    assert bridge_plan.n_waypoints(p0, Q0, p0, -Q0) == 2                           # q and -q: same rotation
    W = bridge_plan.waypoints(p0, Q0, p0 + [0.03, -0.04, 0.02], rot_z(Q0, 1.3))
    assert np.allclose(W[0], np.r_[p0, Q0]) and np.allclose(W[-1, :3], p0 + [0.03, -0.04, 0.02])
    assert np.all(np.linalg.norm(np.diff(W[:, :3], axis=0), axis=1) <= 0.005 + 1e-12)
    assert all(bridge_plan.quat_dist(W[i, 3:], W[i + 1, 3:]) <= 0.05 + 1e-12 for i in range(len(W) - 1))


def hand_made(n_tasks=10):
    """Task 3 (A, bowl) with 1 demo; task 4 (B, bowl) with 2 demos; task 9 (no object) with 1 demo."""
    eps = [(3, 20, 5, 12), (4, 30, 4, 20), (4, 25, 10, 18), (9, 10, 0, 10)]   # task, frames, close at, reopen at
    a = {k: [] for k in ("action", "gripper_opening_m", "eef_pos", "eef_quat", "dist_to_go_m", "step", "episode")}
    rng = np.random.default_rng(0)
    starts = []
    for e, (t, n, c, r) in enumerate(eps):
        starts.append(sum(len(x) for x in a["step"]))
        act = np.zeros((n, 7))
        act[:, 6] = -1
        act[c:r, 6] = 1
        a["action"].append(act)
        a["gripper_opening_m"].append(np.where((np.arange(n) >= c + 3) & (t != 9), 0.006, 0.0) * (act[:, 6] > 0)
                                      + 0.08 * (act[:, 6] <= 0))
        a["eef_pos"].append(rng.uniform(-0.2, 0.2, (n, 3)))
        a["eef_quat"].append(np.tile(Q0, (n, 1)))
        a["dist_to_go_m"].append(rng.uniform(0, 0.5, n))
        a["step"].append(np.arange(n))
        a["episode"].append(np.full(n, e))
    a = {k: np.concatenate(v) for k, v in a.items()}
    a.update(episode_id=np.array([3000, 4000, 4001, 9000]), episode_task_id=np.array([t for t, *_ in eps]),
             episode_success=np.ones(4, bool), episode_frame_start=np.array(starts),
             episode_frame_count=np.array([n for _, n, *_ in eps]), episode_step_start=np.zeros(4, int))
    return a, eps


def test_stage_matching_picks_the_documented_argmin():
    a, eps = hand_made()
    args = steergen.Args(mode="stage_matched", pairs="all", max_candidates=50)
    bridges = bridge_plan.plan(a, 10, args)
    assert sorted({tuple(b["pair"]) for b in bridges}) == [(3, 4), (4, 3)]        # bowl tasks only; 9 carries none
    b = next(b for b in bridges if b["pair"] == [3, 4])
    src = a["episode_frame_start"][0] + 5                                         # A's first closed (grasp) frame
    assert b["source"]["frame"] == src and b["source"]["step"] == 5
    cand = [a["episode_frame_start"][1] + i for i in range(4, 20)] + [a["episode_frame_start"][2] + i for i in range(10, 18)]
    cost = a["dist_to_go_m"][cand] + np.linalg.norm(a["eef_pos"][cand] - a["eef_pos"][src], axis=1)
    assert b["target"]["frame"] == cand[int(np.argmin(cost))]
    assert abs(b["cost"] - cost.min()) < 1e-6 and b["gripper"] == 1.0
    # at most max_candidates, evenly spread over the candidates
    few = bridge_plan.plan(a, 10, steergen.Args(mode="stage_matched", pairs="3-4", max_candidates=3))[0]
    sub = [cand[i] for i in (0, 12, 23)]
    c3 = a["dist_to_go_m"][sub] + np.linalg.norm(a["eef_pos"][sub] - a["eef_pos"][src], axis=1)
    assert few["target"]["frame"] == sub[int(np.argmin(c3))]
    # step-matched: same step in demo j of A and B, gripper as B's first command (9 closes at once)
    sm = bridge_plan.plan(a, 10, steergen.Args(mode="step_matched", pairs="3-4,9-3,3-9", steps="0:12:4"))
    assert [(b["pair"], b["source"]["step"], b["target"]["step"]) for b in sm] == \
        [([3, 4], k, k) for k in (0, 4, 8)] + [([9, 3], k, k) for k in (0, 4, 8)] + [([3, 9], k, k) for k in (0, 4, 8)]
    assert [b["gripper"] for b in sm] == [-1.0] * 6 + [1.0] * 3
    assert all(b["target"]["episode_id"] in (4000, 3000, 9000) for b in sm)
    sm_open = bridge_plan.plan(a, 10, steergen.Args(mode="step_matched", pairs="3-9", steps="0:12:4", gripper="open"))
    assert [b["gripper"] for b in sm_open] == [-1.0] * 3
    with pytest.raises(UserError, match="--gripper"):
        bridge_plan.plan(a, 10, steergen.Args(mode="step_matched", pairs="3-9", gripper="shut"))


def test_cmi_and_random_selection_have_equal_size(tmp_path):
    bridges = [{"id": f"{A}-{B}_{k}", "pair": [A, B], "source": {"step": k}}
               for A in range(3) for B in range(3) if A != B for k in range(50)]
    results = {b["id"]: {"kept": (b["source"]["step"] % 3) != 0} for b in bridges}
    tuples = [{"source": 0, "target": 1, "step": 10, "cmi": 0.1}, {"source": 1, "target": 2, "step": 45, "cmi": 0.3},
              {"source": 2, "target": 0, "step": 95, "cmi": 0.0}, {"source": 0, "target": 2, "step": 0, "cmi": 0.9}]
    (tmp_path / "low_cmi.json").write_text(json.dumps({"format": "resteer-low-cmi", "tuples": tuples}))
    kw = dict(tuples=str(tmp_path / "low_cmi.json"))
    cmi, info = bridge_plan.select(bridges, results, steergen.Args(select="cmi", **kw))
    # steps 8..12 of 0->1 kept: 8, 10, 11; 43..47 of 1->2: 43, 44, 46, 47; 95 of 2->0 is outside the plan
    assert info["cmi_matches"] == len(cmi) == 3 + 4 + 0 + 2          # 0->2 at 0..2: 1, 2
    assert all(results[i]["kept"] for i in cmi)
    few, _ = bridge_plan.select(bridges, results, steergen.Args(select="cmi", max_tuples=2, **kw))
    assert len(few) == 3                                              # the 2 lowest CMI: 2->0 (none) and 0->1
    rnd, _ = bridge_plan.select(bridges, results, steergen.Args(select="random", seed=1, **kw))
    assert len(rnd) == len(cmi) and rnd != cmi and all(results[i]["kept"] for i in rnd)
    assert bridge_plan.select(bridges, results, steergen.Args(select="random", seed=1, **kw))[0] == rnd
    assert len(bridge_plan.select(bridges, results, steergen.Args(select="random", random_keep=20))[0]) == 20
    assert len(bridge_plan.select(bridges, results, steergen.Args(select="all"))[0]) == sum(
        r["kept"] for r in results.values())


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    d = tmp_path_factory.mktemp("demos")
    url = bus_url()
    with sim_daemon(url, "--envs", 2):
        assert collect_demos.main(collect_demos.Args(out=str(d / "logs"), per_task=1, lcm_url=url, sim_id="test-sim",
                                                     tasks="put_bowl_on_plate,turn_on_stove")) == 0
    log_to_dataset.main(log_to_dataset.Args(inputs=[str(d / "logs")], out=str(d / "demos.rsd.zst")))
    return d / "demos.rsd.zst"


def test_real_bridges_resume_and_determinism(demos, tmp_path):
    url = bus_url()
    kw = dict(demos=str(demos), pairs="3-9,9-3", steps="10:40:10", lcm_url=url, sim_id="test-sim", envs=2)
    with sim_daemon(url, "--envs", 2):
        assert steergen.main(steergen.Args(out=str(tmp_path / "a"), **kw)) == 0
        ma = (tmp_path / "a" / "manifest.json").read_bytes()
        da = (tmp_path / "a" / "steergen.rsd.zst").read_bytes()
        assert steergen.main(steergen.Args(out=str(tmp_path / "a"), **kw)) == 0      # nothing left: same bytes
        assert (tmp_path / "a" / "manifest.json").read_bytes() == ma
        assert (tmp_path / "a" / "steergen.rsd.zst").read_bytes() == da
        assert steergen.main(steergen.Args(out=str(tmp_path / "b"), limit=2, **kw)) == 0   # interrupted ...
        assert not json.loads((tmp_path / "b" / "manifest.json").read_text())["complete"]
        assert not (tmp_path / "b" / "steergen.rsd.zst").exists()
        assert steergen.main(steergen.Args(out=str(tmp_path / "b"), **kw)) == 0           # ... and resumed
    m = json.loads(ma)
    mb = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert m["bridges"] == mb["bridges"] and m["complete"] and len(m["bridges"]) == 6
    assert (tmp_path / "b" / "steergen.rsd.zst").read_bytes() == da
    kept = {i: b for i, b in m["bridges"].items() if b["kept"]}
    assert kept and all(b["final_error"] <= 0.05 and b["bridge_steps"] > 0 for b in kept.values())
    a, meta = dataset.load(str(demos))
    s, smeta = dataset.load(str(tmp_path / "a" / "steergen.rsd.zst"))
    assert len(s["episode_id"]) == len(kept) and set(s["source"].tolist()) == {1}
    for e in range(len(s["episode_id"])):
        b = next(b for b in kept.values() if b["episode_id"] == s["episode_id"][e])
        f0 = s["episode_frame_start"][e]
        assert s["step"][f0] == b["source"]["step"]
        assert np.all(s["task_id"][f0:f0 + s["episode_frame_count"][e]] == b["pair"][1])   # labelled with B
        assert np.array_equal(s["state_qpos"][f0], a["state_qpos"][b["source"]["frame"]])  # A's state, bit-exact
        grip = s["action"][f0:f0 + b["bridge_steps"], 6]                                 # the bridge's part
        assert np.all(grip == (1.0 if b["pair"][1] == 9 else -1.0))      # closed into the stove, open into 3
    assert smeta["options"]["source"] == "steergen"
