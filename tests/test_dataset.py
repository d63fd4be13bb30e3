"""The dataset format (tools/dataset.py) and the log converter (tools/log_to_dataset.py):
synthetic logs with every field filled, damaged logs, determinism, --only-success,
and one real episode recorded from the sim daemon."""
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT, TASKS, client, sim_daemon

import dataset
import lcmlog
import log_to_dataset as l2d
from cli import UserError
from resteer import event_t, observation_t, physics_state_t, sim_info_t

T3 = TASKS[:3]
N = 10                                            # steps per synthetic episode
GRIP = [-1, -1, -1, 1, 1, 1, -1, -1, -1, -1]      # gripper of the action executed at step s
STAGES = [0, 0, 0, 1, 1, 1, 2, 2, 2, 2]


def action(ep, s):
    return [0.01 * s, -0.02 * s, 0.5, 0.0, 0.1, -0.1 * (ep % 3), GRIP[s]]


def eef(ep, s):
    return [0.01 * s * s, 0.002 * ep, 0.3]        # path length 0 -> s: 0.01 * s * s


def obs(ep, s, sim="sim-a", env=0, t0=0, task=0, over=False, success=False, mark=0.0):
    o = observation_t()
    o.utime, o.sim_id, o.env_id, o.episode_id = t0 + 50_000 * s, sim, env, ep
    o.scene, o.layout_seed, o.step, o.step_limit, o.episode_over = "libero_goal", 100 + ep, s, 50, over
    o.instruction, o.task_index, o.instruction_step, o.queued_actions = T3[task], task, 0, (5 - s) % 5
    o.last_action = action(ep, s - 1) if s > 0 else [0.0] * 7
    o.n_joints, o.joint_pos, o.joint_vel = 7, [0.1 * s + j for j in range(7)], [0.01 * j for j in range(7)]
    o.gripper_opening_m, o.gripper_command = 0.08 - 0.001 * s, GRIP[s - 1] if s else -1.0
    o.eef_pos, o.eef_quat = eef(ep, s), [1.0, 0.0, 0.0, 0.0]
    o.n_objects, o.object_names = 2, ["bowl", "plate"]
    o.object_pose = [[0.1 * s, 0, 0, 1, 0, 0, 0], [0, 0.2, 0, 1, 0, 0, 0]]
    o.n_fixtures, o.fixture_names, o.fixture_pose = 1, ["cabinet"], [[0.3, 0, 0, 1, 0, 0, 0]]
    o.n_fixture_joints, o.fixture_joint_names, o.fixture_joint_pos = 2, ["top", "knob"], [0.01 * s, 0.0]
    o.n_tasks, o.task_success = 3, [success and t == task for t in range(3)]
    o.first_success_step = [s if success and t == task else -1 for t in range(3)]
    st = o.state = physics_state_t()
    st.utime, st.time_s = o.utime, 0.05 * s
    st.nq, st.qpos = 5, [1000 * ep + s + 0.1 * i + mark for i in range(5)]
    st.nv, st.qvel, st.qacc_warmstart = 4, [0.5 * s] * 4, [-0.25 * s] * 4
    st.nu, st.ctrl, st.na, st.act = 3, [s, 2.0, 3.0], 0, []
    st.nmocap, st.mocap_pos, st.mocap_quat = 1, [[0.3, 0, 0]], [[1, 0, 0, 0]]
    return o


def event(ep, kind, sim="sim-a", env=0, step=0, success=False, t0=0):
    e = event_t()
    e.utime = t0 + 50_000 * step + (1 if kind == event_t.EPISODE_END else -1)  # start before obs 0
    e.sim_id, e.env_id, e.episode_id, e.request_id = sim, env, ep, ep
    e.type, e.step, e.message = kind, step, "synthetic"
    e.end_reason = event_t.END_SUCCESS if success else event_t.END_STEP_LIMIT
    e.instruction, e.success, e.success_step = T3[0], success, step if success else -1
    e.n_tasks, e.first_success_step = 3, [step if success else -1, -1, -1]
    return e


def episode(ep, env=0, success=True, end=True, t0=0, sim="sim-a"):
    """(utime, channel, bytes) of one episode: start event, N + 1 observations, end event."""
    msgs = [event(ep, event_t.EPISODE_START, sim, env, t0=t0)]
    msgs += [obs(ep, s, sim, env, t0, over=s == N, success=success and s == N) for s in range(N + 1)]
    if end:
        msgs.append(event(ep, event_t.EPISODE_END, sim, env, N, success, t0=t0))
    return [(m.utime, "RESTEER_OBS" if isinstance(m, observation_t) else "RESTEER_EVENT", m.encode())
            for m in msgs]


def sim_info(t0=0):
    i = sim_info_t()
    i.utime, i.sim_id, i.scene, i.n_tasks = t0, "sim-a", "libero_goal", 3
    i.task_names, i.task_instructions = ["open_middle_drawer", "bowl_in_drawer", "plate_front"], T3
    return [(t0, "RESTEER_SIM_INFO", i.encode())]


def convert(tmp_path, inputs, name="out.rsd.zst", **kw):
    out = str(tmp_path / name)
    assert l2d.main(l2d.Args([str(p) for p in inputs], out, **kw)) == 0
    return dataset.load(out)


def test_dataset_round_trip_is_deterministic_and_never_pickles(tmp_path):
    arrays = {"b": np.arange(6, dtype=np.int16).reshape(2, 3), "a": np.array([True, False]),
              "empty": np.zeros((3, 0), np.float64)}
    dataset.save(tmp_path / "x.rsd.zst", arrays, {"note": "x", "n": np.int64(3)})
    dataset.save(tmp_path / "y.rsd.zst", dict(reversed(arrays.items())), {"n": 3, "note": "x"})
    assert (tmp_path / "x.rsd.zst").read_bytes() == (tmp_path / "y.rsd.zst").read_bytes()
    got, meta = dataset.load(tmp_path / "x.rsd.zst")
    assert meta == {"note": "x", "n": 3, "format": "resteer-dataset", "format_version": 1}
    for k, v in arrays.items():
        assert got[k].dtype == v.dtype and np.array_equal(got[k], v)
    with pytest.raises(ValueError):
        dataset.save(tmp_path / "z.rsd.zst", {"o": np.array([{}], dtype=object)}, {})
    (tmp_path / "bad.rsd.zst").write_bytes(b"not a dataset")
    with pytest.raises(ValueError):
        dataset.load(tmp_path / "bad.rsd.zst")


def test_converter_frames_labels_stages_and_republished_steps(tmp_path, capsys):
    a = sim_info() + episode(7, env=1) + [(1, "RESTEER_ACTION", b"ignored"), (2, "RESTEER_OBS", b"junk")]
    b = episode(5, env=0, t0=10)
    again = obs(5, 4, task=2, mark=0.5, t0=11)           # instruction applied "now" at step 4
    b.insert(6, (again.utime, "RESTEER_OBS", again.encode()))
    mixed = sorted(a + b, key=lambda m: m[0])           # one lcm-logger recording, interleaved
    (tmp_path / "logs" / "sub").mkdir(parents=True)
    lcmlog.write(str(tmp_path / "logs" / "sub" / "rec.lcmlog"), mixed)
    lcmlog.write(str(tmp_path / "logs" / "b.lcmlog.zst"), episode(9))
    (tmp_path / "logs" / "notes.txt").write_text("not a log")
    arr, meta = convert(tmp_path, [tmp_path / "logs"])
    assert "1 undecodable messages on RESTEER_OBS" in capsys.readouterr().err
    assert meta["episode_files"] == ["b.lcmlog.zst", "sub/rec.lcmlog", "sub/rec.lcmlog"]
    assert list(arr["episode_id"]) == [9, 5, 7] and "episode_env_id" not in arr
    assert list(arr["episode_frame_count"]) == [N] * 3 and list(arr["episode_frame_start"]) == [0, N, 2 * N]
    assert arr["step"].dtype == np.int32 and list(arr["step"]) == list(range(N)) * 3
    assert list(arr["episode"]) == [0] * N + [1] * N + [2] * N
    assert arr["stage"].dtype == np.int8 and list(arr["stage"]) == STAGES * 3
    for e, ep in enumerate([9, 5, 7]):
        f = slice(e * N, (e + 1) * N)
        assert np.allclose(arr["action"][f], [action(ep, s) for s in range(N)])
        assert np.allclose(arr["eef_pos"][f], [eef(ep, s) for s in range(N)])
        assert np.allclose(arr["dist_to_go_m"][f], [0.01 * (N * N - s * s) for s in range(N)], atol=1e-6)
        assert np.allclose(arr["final_eef_pos"][e], eef(ep, N))
        assert np.array_equal(arr["final_state_qpos"][e], obs(ep, N).state.qpos)
        qpos = [obs(ep, s, mark=0.5 if (ep, s) == (5, 4) else 0).state.qpos for s in range(N)]
        assert np.array_equal(arr["state_qpos"][f], qpos)
    assert list(arr["task_id"][N:2 * N]) == [0, 0, 0, 0, 2, 0, 0, 0, 0, 0], "the last step 4 wins"
    assert meta["counts"]["replaced_steps"] == 1
    shapes = {"action": (30, 7), "joint_pos": (30, 7), "object_pose": (30, 2, 7), "fixture_pose": (30, 1, 7),
              "fixture_joint_pos": (30, 2), "task_success": (30, 3), "state_qpos": (30, 5),
              "state_qvel": (30, 4), "state_ctrl": (30, 3), "state_act": (30, 0),
              "state_mocap_pos": (30, 1, 3), "state_mocap_quat": (30, 1, 4), "state_time_s": (30,),
              "final_state_qpos": (3, 5), "episode_success": (3,), "gripper_command": (30,)}
    for k, shape in shapes.items():
        assert arr[k].shape == shape, k
    assert arr["eef_quat"].dtype == np.float32 and arr["state_qvel"].dtype == np.float64
    assert arr["task_success"].dtype == bool and arr["source"].dtype == np.int8
    assert meta["object_names"] == ["bowl", "plate"] and meta["fixture_joint_names"] == ["top", "knob"]
    assert meta["task_instructions"] == T3 and meta["task_names"][0] == "open_middle_drawer"
    assert meta["files"][0]["name"] == "b.lcmlog.zst" and meta["files"][0]["damage"] is None
    assert meta["files"][0]["lcm_events"] > 0
    assert meta["options"] == {"source": "demo", "only_success": False} and meta["dropped"] == []
    out = subprocess.run([sys.executable, str(ROOT / "tools" / "dataset.py"), str(tmp_path / "out.rsd.zst")],
                         capture_output=True, text=True, check=True).stdout
    assert "episodes\t3" in out and f"task\t0\t{3 * N - 1}\t{T3[0]}" in out
    assert "array\tstate_qpos\t(30, 5)\tfloat64" in out


def offset_of(events, k):
    return len(lcmlog.encode(events[:k]))


def test_truncated_corrupt_and_cut_zst_logs_keep_complete_episodes(tmp_path, capsys):
    # incompressible filler inside episode 2, so that a cut .zst still holds whole blocks before it
    mid = len(episode(1)) + 6
    filler = (0, "RESTEER_IMAGE_AGENTVIEW", np.random.default_rng(0).bytes(300_000))
    events = (episode(1) + episode(2))[:mid] + [filler] + episode(2)[6:]
    data = lcmlog.encode(events)
    cases = {"cut.lcmlog": data[:offset_of(events, mid) + 100],
             "flip.lcmlog": bytearray(data)}
    off = offset_of(events, mid)
    cases["flip.lcmlog"][off:off + 8] = bytes(b ^ 0xFF for b in data[off:off + 8])
    lcmlog.write(str(tmp_path / "whole.lcmlog.zst"), events)
    z = (tmp_path / "whole.lcmlog.zst").read_bytes()
    cases["cut.lcmlog.zst"] = z[:int(len(z) * 0.75)]
    for name, blob in cases.items():
        (tmp_path / name).write_bytes(bytes(blob))
        arr, meta = convert(tmp_path, [tmp_path / name], name + ".rsd.zst")
        err = capsys.readouterr().err
        assert list(arr["episode_id"]) == [1], name
        assert len(meta["dropped"]) == 1 and meta["dropped"][0]["episode_id"] == 2
        assert "incomplete" in meta["dropped"][0]["reason"]
        assert meta["files"][0]["damage"] and "warning:" in err
        assert sum(line.startswith("dropped: ") for line in err.splitlines()) == 1
    with pytest.raises(UserError, match="no such file"):
        l2d.main(l2d.Args([str(tmp_path / "nothing")], str(tmp_path / "n.rsd.zst")))
    lcmlog.write(str(tmp_path / "only2.lcmlog"), episode(2)[:6])
    with pytest.raises(UserError, match="no episodes to write"):
        l2d.main(l2d.Args([str(tmp_path / "only2.lcmlog")], str(tmp_path / "n.rsd.zst")))


def test_same_logs_give_byte_identical_datasets(tmp_path):
    for run, t0 in (("r1", 0), ("r2", 123_456_789)):     # the same seeds recorded at another time
        (tmp_path / run).mkdir()
        lcmlog.write(str(tmp_path / run / "000001.lcmlog.zst"), sim_info(t0) + episode(1, t0=t0))
        lcmlog.write(str(tmp_path / run / "000002.lcmlog.zst"), episode(2, env=1, t0=t0))
    a1, m1 = convert(tmp_path, [tmp_path / "r1"], "a.rsd.zst")
    convert(tmp_path, [tmp_path / "r1"], "b.rsd.zst")
    assert (tmp_path / "a.rsd.zst").read_bytes() == (tmp_path / "b.rsd.zst").read_bytes()
    a2, m2 = convert(tmp_path, [tmp_path / "r2"], "c.rsd.zst")
    assert a1.keys() == a2.keys() and all(np.array_equal(a1[k], a2[k]) for k in a1)
    assert m1 == m2
    assert (tmp_path / "a.rsd.zst").read_bytes() == (tmp_path / "c.rsd.zst").read_bytes()


def test_only_success(tmp_path):
    no_end_ok = episode(3, success=True, end=False)   # success from the last observation
    lcmlog.write(str(tmp_path / "1.lcmlog"), episode(1, success=True))
    lcmlog.write(str(tmp_path / "2.lcmlog"), episode(2, success=False))
    lcmlog.write(str(tmp_path / "3.lcmlog"), no_end_ok)
    lcmlog.write(str(tmp_path / "4.lcmlog"), episode(4, success=False, end=False))
    arr, meta = convert(tmp_path, [tmp_path], "all.rsd.zst", source="steergen")
    assert list(arr["episode_id"]) == [1, 2, 3, 4]
    assert list(arr["episode_success"]) == [True, False, True, False]
    assert set(arr["source"]) == {1} and list(arr["episode_source"]) == [1] * 4
    arr, meta = convert(tmp_path, [tmp_path], "ok.rsd.zst", only_success=True)
    assert list(arr["episode_id"]) == [1, 3] and meta["counts"]["not_success"] == 2
    assert meta["options"]["only_success"] is True and len(arr["step"]) == 2 * N


def test_real_episode_from_the_sim(tmp_path, url):
    recorded = []
    with sim_daemon(url):
        sim = client(url)
        sim.bus.lc.subscribe(".*", lambda ch, data: recorded.append((len(recorded), ch, bytes(data))))
        o = sim.reset(0, seed=5, instruction=TASKS[3], step_limit=12)
        grip = np.zeros((6, 7))
        grip[:, 6] = -1
        o = sim.act(o, grip, 6)
        grip[:, 6] = 1
        o = sim.act(o, grip, 6)
        assert o.episode_over and o.step == 12
        sim.wait(lambda: any(e.type == event_t.EPISODE_END for e in sim.events), "episode end", 5)
        sim.wait(lambda: any(ch == "RESTEER_SIM_INFO" for _, ch, _ in recorded), "sim info", 3)
    lcmlog.write(str(tmp_path / "rec.lcmlog"), recorded)
    arr, meta = convert(tmp_path, [tmp_path / "rec.lcmlog"])
    seen = [observation_t.decode(d) for _, ch, d in recorded if ch == "RESTEER_OBS"]
    assert len(arr["step"]) == 12 and list(arr["step"]) == list(range(12))
    for s in range(12):
        assert np.array_equal(arr["state_qpos"][s], seen[s].state.qpos)
        assert np.array_equal(arr["state_qvel"][s], seen[s].state.qvel)
    assert np.array_equal(arr["final_state_qpos"][0], seen[12].state.qpos)
    assert list(arr["stage"]) == [0] * 6 + [1] * 6 and np.all(arr["action"][6:, 6] == 1)
    assert meta["task_instructions"] == TASKS and meta["task_names"][3]
    assert arr["episode_layout_seed"][0] == 5 and not arr["episode_success"][0]


def switch_dataset():
    """Two episodes by hand: ep 0 switches from task 0 to task 2 at step 4 (of 6), ep 1 never switches."""
    task = np.array([0, 0, 0, 0, 2, 2, 1, 1, 1], np.int16)
    step = np.array([0, 1, 2, 3, 4, 5, 0, 1, 2], np.int32)
    arrays = {"task_id": task, "step": step, "episode": np.array([0] * 6 + [1] * 3, np.int32),
              "action": np.arange(9 * 7, dtype=np.float32).reshape(9, 7),
              "episode_frame_start": np.array([0, 6], np.int64), "episode_frame_count": np.array([6, 3], np.int32),
              "episode_step_start": np.array([0, 0], np.int32), "episode_id": np.array([7, 8], np.int64),
              "final_state_qpos": np.ones((2, 3))}
    return arrays, {"task_instructions": ["a", "b", "c"]}


def test_from_switch_keeps_each_episodes_frames_from_its_instruction_change(tmp_path):
    import train_bc
    arrays, meta = switch_dataset()
    out, m = dataset.from_switch(arrays, meta)
    assert out["task_id"].tolist() == [2, 2, 1, 1, 1] and out["step"].tolist() == [4, 5, 0, 1, 2]
    assert out["action"].tolist() == arrays["action"][[4, 5, 6, 7, 8]].tolist()
    assert out["episode_frame_start"].tolist() == [0, 2] and out["episode_frame_count"].tolist() == [2, 3]
    assert out["episode_step_start"].tolist() == [4, 0] and out["episode_id"].tolist() == [7, 8]
    assert m["filters"] == [{"from_switch": True, "frames_in": 9, "frames_out": 5}] and "filters" not in meta
    ci, pad = train_bc.chunk_index(out["episode"], 3)          # still one contiguous block per episode
    assert ci[1].tolist() == [1, 1, 1] and pad[1].tolist() == [False, True, True]
    # the CLI writes the copy (input hash recorded); a file that is not a dataset: one error line
    src = tmp_path / "in.rsd.zst"
    dataset.save(str(src), arrays, meta)
    res = subprocess.run([sys.executable, str(ROOT / "tools" / "dataset.py"), str(src), "--from-switch",
                          str(tmp_path / "after.rsd.zst")], capture_output=True, text=True)
    assert res.returncode == 0 and "frames\t5" in res.stdout
    back, bm = dataset.load(str(tmp_path / "after.rsd.zst"))
    assert back["step"].tolist() == [4, 5, 0, 1, 2] and len(bm["filters"][0]["input_sha256"]) == 64
    with pytest.raises(ValueError, match="no frame"):                     # keep_frames never empties an episode
        dataset.keep_frames(arrays, np.arange(9) < 6)
    bad = dict(arrays, action=arrays["action"][:5])
    with pytest.raises(ValueError, match="not one per frame"):
        dataset.from_switch(bad, meta)
    (tmp_path / "junk.rsd.zst").write_bytes(b"junk")
    res = subprocess.run([sys.executable, str(ROOT / "tools" / "dataset.py"), str(tmp_path / "junk.rsd.zst"),
                          "--from-switch", str(tmp_path / "x.rsd.zst")], capture_output=True, text=True)
    assert res.returncode != 0 and res.stderr.strip().startswith("error:") and len(res.stderr.strip().splitlines()) == 1


def test_split_step_start_writes_whole_episodes_per_start_step(tmp_path):
    import train_bc
    arrays, meta = switch_dataset()
    third = {"task_id": [3, 3], "step": [40, 41], "episode": [2, 2], "action": np.full((2, 7), -1.0)}
    arrays = {n: np.concatenate([a, np.asarray(third[n], a.dtype)]) for n, a in arrays.items() if n in third} | {
        "episode_frame_start": np.array([0, 6, 9], np.int64), "episode_frame_count": np.array([6, 3, 2], np.int32),
        "episode_step_start": np.array([4, 0, 40], np.int32), "episode_id": np.array([7, 8, 9], np.int64),
        "final_state_qpos": np.arange(9.0).reshape(3, 3)}
    meta = dict(meta, episode_files=["a.log", "b.log", "c.log"], counts={"episodes": 3, "frames": 11})
    parts = dataset.split_by_step_start(arrays, meta)
    assert sorted(parts) == [0, 4, 40]
    a, m = parts[40]                                              # the last episode alone, renumbered 0
    assert a["episode"].tolist() == [0, 0] and a["step"].tolist() == [40, 41] and a["action"].min() == -1
    assert a["episode_frame_start"].tolist() == [0] and a["episode_frame_count"].tolist() == [2]
    assert a["episode_id"].tolist() == [9] and a["final_state_qpos"].tolist() == [[6.0, 7.0, 8.0]]
    assert m["episode_files"] == ["c.log"] and m["counts"] == {"episodes": 1, "frames": 2}
    assert m["filters"] == [{"episode_step_start": 40, "episodes_in": 3, "episodes_out": 1}] and "filters" not in meta
    a, m = parts[4]
    assert a["step"].tolist() == [0, 1, 2, 3, 4, 5] and a["episode_id"].tolist() == [7] and m["episode_files"] == ["a.log"]
    assert train_bc.chunk_index(a["episode"], 3)[0][-1].tolist() == [5, 5, 5]   # chunks stay inside the episode
    with pytest.raises(ValueError, match="one per episode"):
        dataset.keep_episodes(dict(arrays, episode_id=arrays["episode_id"][:2]), meta, np.ones(3, bool))
    # the CLI: one file per start step, listed on stdout; their frames add up to the input's
    src = tmp_path / "in.rsd.zst"
    dataset.save(str(src), arrays, meta)
    res = subprocess.run([sys.executable, str(ROOT / "tools" / "dataset.py"), str(src), "--split-step-start",
                          str(tmp_path / "by_k")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    rows = [ln.split("\t") for ln in res.stdout.splitlines() if ln.startswith("split")]
    assert [r[1] for r in rows] == ["0", "4", "40"] and [r[4] for r in rows] == ["3 frames", "6 frames", "2 frames"]
    back, bm = dataset.load(str(tmp_path / "by_k" / "k040.rsd.zst"))
    assert back["step"].tolist() == [40, 41] and len(bm["filters"][0]["input_sha256"]) == 64
    res = subprocess.run([sys.executable, str(ROOT / "tools" / "dataset.py"), str(src), "--split-step-start",
                          str(tmp_path / "x"), "--from-switch", str(tmp_path / "y.rsd.zst")], capture_output=True, text=True)
    assert res.returncode != 0 and res.stderr.strip().startswith("error:")


def task_episodes(eps, first_id):
    """A dataset of episodes (first-frame task, last-frame task, frames): every frame but the last under the
    first task, actions = the episode's index, ids from first_id, files a, b, c, ..."""
    n_ep = len(eps)
    counts = np.array([n for *_, n in eps], np.int32)
    task = np.concatenate([np.r_[np.full(n - 1, a), b] for a, b, n in eps]).astype(np.int32)
    arrays = {"task_id": task, "step": np.concatenate([np.arange(n) for *_, n in eps]).astype(np.int32),
              "episode": np.repeat(np.arange(n_ep), counts).astype(np.int32),
              "action": np.repeat(np.arange(float(n_ep)), counts)[:, None] * np.ones(7),
              "episode_frame_start": (np.cumsum(counts) - counts).astype(np.int64), "episode_frame_count": counts,
              "episode_step_start": np.zeros(n_ep, np.int32),
              "episode_id": np.arange(first_id, first_id + n_ep, dtype=np.int64)}
    meta = {"format": dataset.FORMAT, "format_version": 1, "episode_files": list("abcdefgh"[:n_ep]),
            "counts": {"episodes": n_ep, "frames": int(counts.sum())}}
    return arrays, meta


def test_fastest_keeps_each_tasks_shorter_episodes_whole(tmp_path):
    # five episodes: (first-frame task, last-frame task, frames); the last frame's task decides
    arrays, meta = task_episodes([(0, 1, 2), (0, 1, 6), (1, 1, 4), (2, 2, 3), (2, 2, 9)], first_id=10)
    counts = arrays["episode_frame_count"]
    out, m = dataset.fastest(arrays, meta)          # task 1: lengths 2, 6, 4 -> median 4; task 2: 3, 9 -> 6
    assert out["episode_id"].tolist() == [10, 12, 13] and out["episode_frame_count"].tolist() == [2, 4, 3]
    assert out["episode_frame_start"].tolist() == [0, 2, 6] and out["action"][:, 0].tolist() == [0] * 2 + [2] * 4 + [3] * 3
    assert m["episode_files"] == ["a", "c", "d"] and m["counts"] == {"episodes": 3, "frames": 9}
    assert m["filters"] == [{"fastest_quantile_per_task": 0.5, "episodes_in": 5, "episodes_out": 3}]
    assert dataset.fastest(arrays, meta, 1.0)[0]["episode_id"].tolist() == [10, 11, 12, 13, 14]
    assert dataset.fastest(arrays, meta, 0.0)[0]["episode_id"].tolist() == [10, 13]   # each task's shortest
    src, dst = tmp_path / "in.rsd.zst", tmp_path / "fast.rsd.zst"
    dataset.save(str(src), arrays, meta)
    run = lambda *a: subprocess.run([sys.executable, str(ROOT / "tools" / "dataset.py"), str(src), *a],
                                    capture_output=True, text=True)
    res = run("--fastest", str(dst))
    assert res.returncode == 0 and "episodes\t3" in res.stdout, res.stderr
    back, bm = dataset.load(str(dst))
    assert back["episode_id"].tolist() == [10, 12, 13] and len(bm["filters"][0]["input_sha256"]) == 64
    for bad in (["--fastest", str(dst), "--quantile", "1.5"], ["--fastest", str(dst), "--from-switch", str(dst)]):
        res = run(*bad)
        assert res.returncode != 0 and res.stderr.strip().startswith("error:") and len(res.stderr.strip().splitlines()) == 1


def test_split_task_writes_each_targets_episodes_whole(tmp_path):
    # four episodes: (first-frame task, last-frame task, frames); a bridge is its target's (the last frame's)
    arrays, meta = task_episodes([(0, 2, 3), (1, 1, 2), (0, 2, 4), (1, 0, 2)], first_id=20)
    counts = arrays["episode_frame_count"]
    assert dataset.episode_task(arrays).tolist() == [2, 1, 2, 0]
    parts = dataset.split_by_task(arrays, meta)
    assert sorted(parts) == [0, 1, 2]
    a, m = parts[2]                                   # episodes 0 and 2, whole (their first frames are task 0)
    assert a["episode_id"].tolist() == [20, 22] and a["task_id"].tolist() == [0, 0, 2, 0, 0, 0, 2]
    assert a["episode"].tolist() == [0] * 3 + [1] * 4 and a["episode_frame_start"].tolist() == [0, 3]
    assert m["episode_files"] == ["a", "c"] and m["filters"] == [{"episode_task_id": 2, "episodes_in": 4,
                                                                  "episodes_out": 2}]
    src = tmp_path / "in.rsd.zst"
    dataset.save(str(src), arrays, meta)
    run = lambda *a: subprocess.run([sys.executable, str(ROOT / "tools" / "dataset.py"), str(src), *a],
                                    capture_output=True, text=True)
    res = run("--split-task", str(tmp_path / "by_task"))
    assert res.returncode == 0, res.stderr
    rows = [ln.split("\t") for ln in res.stdout.splitlines() if ln.startswith("split")]
    assert [r[1] for r in rows] == ["0", "1", "2"] and sum(int(r[4].split()[0]) for r in rows) == int(counts.sum())
    back, bm = dataset.load(str(tmp_path / "by_task" / "t01.rsd.zst"))
    assert back["episode_id"].tolist() == [21] and len(bm["filters"][0]["input_sha256"]) == 64
    res = run("--split-task", str(tmp_path / "x"), "--split-step-start", str(tmp_path / "y"))
    assert res.returncode != 0 and res.stderr.strip().startswith("error:") and len(res.stderr.strip().splitlines()) == 1


# ---------------------------------------------------------------------------- camera frames (format 2)
def with_images(events, drop_step=None):
    """events plus, after each observation, its agentview JPEG frame (none for step drop_step)."""
    from test_export_lerobot import image
    out = []
    for t, ch, data in events:
        out.append((t, ch, data))
        if ch == "RESTEER_OBS":
            o = observation_t.decode(data)
            if o.step != drop_step:
                out.append((t + 1, "RESTEER_IMAGE_AGENTVIEW", image(o.episode_id, o.step, "agentview", env=o.env_id).encode()))
    return out


def test_images_are_stored_per_frame_and_plain_datasets_keep_their_bytes(tmp_path):
    from test_export_lerobot import SIZE, pixel
    plain, cam = tmp_path / "plain.lcmlog", tmp_path / "cam" / "a.lcmlog"
    cam.parent.mkdir()
    lcmlog.write(str(plain), sim_info() + episode(0) + episode(1, env=1))
    lcmlog.write(str(cam), with_images(sim_info() + episode(0) + episode(1, env=1)))
    a0, m0 = convert(tmp_path, [plain], "p.rsd.zst")
    a1, m1 = convert(tmp_path, [cam], "c.rsd.zst")                     # images in the log, no --images
    assert m0["format_version"] == m1["format_version"] == 1 and "images" not in m1 and not dataset.cameras(a1)
    strip = lambda m: {k: v for k, v in m.items() if k not in ("files", "episode_files", "counts")}  # noqa: E731
    assert strip(m0) == strip(m1) and all(np.array_equal(a0[k], a1[k]) for k in a0) and set(a0) == set(a1)
    a2, m2 = convert(tmp_path, [cam], "i.rsd.zst", images=True)
    assert m2["format_version"] == 2 and dataset.cameras(a2) == ["agentview"] and m2["options"]["images"]
    assert m2["images"]["cameras"] == ["agentview"] and m2["images"]["size"] == {"agentview": [SIZE, SIZE]}
    assert all(np.array_equal(a0[k], a2[k]) for k in a0)               # the other arrays are unchanged
    assert len(a2["image_agentview_offset"]) == len(a2["step"]) + 1
    for f in range(len(a2["step"])):                                    # frame f: its observation's image
        img = dataset.image(a2, "agentview", f)
        assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
        want = pixel(int(a2["episode_id"][a2["episode"][f]]), int(a2["step"][f]), "agentview")[0]
        assert abs(int(img[:, :SIZE // 2].mean()) - want) <= 3
    # deterministic; filters re-pack the frames' files
    b = dataset.encode(a2, m2)
    assert dataset.encode(*dataset.decode(b)) == b
    keep = a2["step"] >= 3
    k = dataset.keep_frames(a2, keep)
    assert len(k["image_agentview_offset"]) == keep.sum() + 1
    assert dataset.image_file(k, "agentview", 0) == dataset.image_file(a2, "agentview", int(np.argmax(keep)))
    with pytest.raises(KeyError, match="no camera 'wrist'"):
        dataset.image(a2, "wrist", 0)
    # a frame without its camera frame drops the episode (one reason), a plain file still converts
    lcmlog.write(str(cam), with_images(sim_info() + episode(0), drop_step=4))
    res = subprocess.run([sys.executable, str(ROOT / "tools" / "log_to_dataset.py"), str(cam), "--images", "--out",
                          str(tmp_path / "d.rsd.zst")], capture_output=True, text=True)
    assert res.returncode == 1 and "without a 'agentview' camera frame (first: step 4" in res.stderr


def test_a_newer_dataset_version_is_refused_and_version_1_loads(tmp_path):
    arrays = {"step": np.arange(3, dtype=np.int32)}
    b = dataset.encode(arrays, {})
    assert dataset.decode(b)[1]["format_version"] == 1
    import json as _json
    import zipfile as _zip
    import io as _io
    import zstandard
    raw = _io.BytesIO()
    with _zip.ZipFile(raw, "w") as zf:
        zf.writestr("meta.json", _json.dumps({"format": "resteer-dataset", "format_version": dataset.FORMAT_VERSION + 1}))
    with pytest.raises(ValueError, match="newer than this reader"):
        dataset.decode(zstandard.ZstdCompressor().compress(raw.getvalue()))
