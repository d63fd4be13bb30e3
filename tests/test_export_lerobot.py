"""tools/export_lerobot.py: a tiny camera dataset (logs generated here: two episodes, one with an
instruction switch) -> LeRobot v2.1 and v3.0 exports, loaded with the real lerobot package's
LeRobotDataset (in .venv-lerobot, `make lerobot`; skipped when it is not installed)."""
from __future__ import annotations

import io
import json
import subprocess

import numpy as np
import pytest
from conftest import ROOT

import dataset
import lcmlog
import log_to_dataset as l2d
import openpi_backend as ob
from resteer import event_t, image_t, observation_t
from test_dataset import T3, event, obs, sim_info

LEROBOT_PY = ROOT / ".venv-lerobot" / "bin" / "python"
SIZE = 128                     # camera size of the logs: the export resizes (with padding) to 224
SWITCH = 5                     # episode 0: task 0 for steps 0..4, task 2 from step 5 (the switch frame)
STEPS = (10, 8)                # observations per episode (frames = observations - 1)


def pixel(ep, s, cam):
    """Left / right half values of the frame of (episode, step, camera): alignment and flip checks."""
    base = 20 * s + 100 * ep + (7 if cam == "wrist" else 0)
    return base % 200 + 20, (base + 50) % 200 + 20


def jpeg(ep, s, cam):
    from PIL import Image
    a = np.zeros((SIZE, SIZE, 3), np.uint8)
    left, right = pixel(ep, s, cam)
    a[:, :SIZE // 2], a[:, SIZE // 2:] = left, right
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def image(ep, s, cam, sim="sim-a", env=0, t0=0):
    m = image_t()
    m.utime, m.sim_id, m.env_id, m.episode_id, m.step = t0 + 50_000 * s + 1, sim, env, ep, s
    m.camera, m.width, m.height, m.encoding = cam, SIZE, SIZE, image_t.JPEG
    m.data = jpeg(ep, s, cam)
    m.size = len(m.data)
    return m


def write_logs(tmp_path):
    """Episode 0 switches task 0 -> 2 at step SWITCH (as a switch rollout's observations say), episode 1
    runs task 1; each observation is followed by its agentview and wrist frames."""
    paths = []
    for ep, n in enumerate(STEPS):
        msgs = [(0, "RESTEER_SIM_INFO", sim_info()[0][2]), (0, "RESTEER_EVENT", event(ep, event_t.EPISODE_START).encode())]
        for s in range(n):
            task = (0 if s < SWITCH else 2) if ep == 0 else 1
            o = obs(ep, s, task=task, over=s == n - 1, success=s == n - 1)
            msgs.append((o.utime, "RESTEER_OBS", o.encode()))
            for cam in ("agentview", "wrist"):
                msgs.append((o.utime + 1, "RESTEER_IMAGE_" + cam.upper(), image(ep, s, cam).encode()))
        msgs.append((10**7, "RESTEER_EVENT", event(ep, event_t.EPISODE_END, step=n - 1, success=True).encode()))
        p = tmp_path / "logs" / f"{ep:03d}.lcmlog.zst"
        p.parent.mkdir(exist_ok=True)
        lcmlog.write(str(p), msgs)
        paths.append(p)
    return paths


def camera_dataset(tmp_path):
    write_logs(tmp_path)
    out = tmp_path / "cam.rsd.zst"
    assert l2d.main(l2d.Args([str(tmp_path / "logs")], str(out), images=True)) == 0
    return out


def expected_tasks():
    tasks = []
    for ep, n in enumerate(STEPS):
        tasks += [T3[(0 if s < SWITCH else 2) if ep == 0 else 1] for s in range(n - 1)]
    return tasks


def lerobot_available() -> bool:
    if not LEROBOT_PY.exists():
        return False
    return subprocess.run([str(LEROBOT_PY), "-c", "import lerobot.datasets.lerobot_dataset, pyarrow"],
                          capture_output=True).returncode == 0


needs_lerobot = pytest.mark.skipif(not lerobot_available(),
                                   reason="lerobot not installed (make lerobot: .venv-lerobot)")

LOAD = r"""
import json, sys
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root, repo = sys.argv[1], sys.argv[2]
ds = LeRobotDataset(repo, root=root)
items = [ds[i] for i in range(len(ds))]
def img(t):   # CHW float [0, 1] -> left / right half mean values 0..255
    a = (t.numpy() * 255).round()
    return [float(a[:, :, 60:100].mean()), float(a[:, :, 124:164].mean())]
print(json.dumps({
    "len": len(ds), "episodes": ds.num_episodes, "fps": ds.fps,
    "features": {k: {"dtype": v["dtype"], "shape": list(v["shape"])} for k, v in ds.features.items()},
    "shape": {k: list(items[0][k].shape) for k in ("image", "wrist_image", "state", "actions")},
    "dtype": {k: str(items[0][k].dtype) for k in ("image", "wrist_image", "state", "actions")},
    "task": [it["task"] for it in items],
    "episode_index": [int(it["episode_index"]) for it in items],
    "frame_index": [int(it["frame_index"]) for it in items],
    "state": [it["state"].tolist() for it in items],
    "actions": [it["actions"].tolist() for it in items],
    "image": [img(it["image"]) for it in items], "wrist": [img(it["wrist_image"]) for it in items],
}))
"""


def export(tmp_path, src, fmt):
    out = tmp_path / f"export_{fmt}"
    res = subprocess.run([str(LEROBOT_PY), str(ROOT / "tools" / "export_lerobot.py"), str(src), "--out", str(out),
                          "--format", fmt, "--repo-id", "resteer/tiny"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == str(out)
    return out


def load(out):
    res = subprocess.run([str(LEROBOT_PY), "-c", LOAD, str(out), "resteer/tiny"], capture_output=True, text=True,
                         timeout=600, env={"HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "PATH": "/usr/bin:/bin",
                                           "HOME": str(out.parent)})
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def check_loaded(got, src):
    a, meta = dataset.load(str(src))
    n = len(a["step"])
    assert got["len"] == n == sum(STEPS) - len(STEPS) and got["episodes"] == 2 and got["fps"] == 20
    assert got["shape"] == {"image": [3, 224, 224], "wrist_image": [3, 224, 224], "state": [8], "actions": [7]}
    assert got["dtype"] == {"image": "torch.float32", "wrist_image": "torch.float32", "state": "torch.float32",
                            "actions": "torch.float32"}
    assert got["task"] == expected_tasks()
    switch = [i for i in range(1, n) if got["task"][i] != got["task"][i - 1] and
              got["episode_index"][i] == got["episode_index"][i - 1]]
    assert switch == [SWITCH]                           # the switch frame: episode 0, step 5
    assert got["episode_index"] == [0] * (STEPS[0] - 1) + [1] * (STEPS[1] - 1)
    assert got["frame_index"] == list(range(STEPS[0] - 1)) + list(range(STEPS[1] - 1))
    np.testing.assert_allclose(got["actions"], a["action"], atol=1e-6)
    for f in range(n):   # the serve map's state of the frame's observation
        o = l2d_obs(a, f)
        want = np.concatenate([ob.STATE[s](o) for s in ob.LIBERO_MAP["inputs"]["observation/state"]["state"]])
        np.testing.assert_allclose(got["state"][f], want, atol=1e-6)
        ep, s = int(a["episode"][f]), int(a["step"][f])
        for key, cam in (("image", "agentview"), ("wrist", "wrist")):
            left, right = pixel(ep, s, cam)       # flipped horizontally, as the LIBERO map serves it
            np.testing.assert_allclose(got[key][f], [right, left], atol=4)


def l2d_obs(a, f):
    import export_lerobot
    return export_lerobot.frame_obs(a, f, None)


def test_camera_dataset_aligns_frames_with_their_observations(tmp_path):
    src = camera_dataset(tmp_path)
    a, meta = dataset.load(str(src))
    assert meta["format_version"] == 2 and dataset.cameras(a) == ["agentview", "wrist"]
    for f in range(len(a["step"])):
        ep, s = int(a["episode"][f]), int(a["step"][f])
        img = dataset.image(a, "agentview", f)
        assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
        assert abs(int(img[:, :SIZE // 2].mean()) - pixel(ep, s, "agentview")[0]) <= 3


@needs_lerobot
@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_export_loads_in_lerobot(tmp_path, fmt):
    src = camera_dataset(tmp_path)
    out = export(tmp_path, src, fmt)
    if fmt == "v2.1":
        info = json.loads((out / "meta" / "info.json").read_text())
        assert info["codebase_version"] == "v2.1" and info["total_frames"] == sum(STEPS) - 2
        assert sorted(info["features"]) == sorted(["image", "wrist_image", "state", "actions", "timestamp",
                                                   "frame_index", "episode_index", "index", "task_index"])
        # what openpi's pinned lerobot (v2.1) does to read the frames: datasets' parquet loader on data/
        hf = ("import datasets, sys; d = datasets.load_dataset('parquet', data_dir=sys.argv[1], split='train'); "
              "x = d[0]; print(len(d), type(x['image']).__name__, x['image'].size, len(x['state']), len(x['actions']))")
        res = subprocess.run([str(LEROBOT_PY), "-c", hf, str(out / "data")], capture_output=True, text=True,
                             timeout=600, env={"HF_DATASETS_OFFLINE": "1", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
        assert res.returncode == 0, res.stderr[-3000:]
        assert res.stdout.split()[:2] == [str(sum(STEPS) - 2), "PngImageFile"] and res.stdout.split()[-2:] == ["8", "7"]
        # the current lerobot reads v2.1 only through its converter (as a user of a v2.1 export would)
        res = subprocess.run([str(LEROBOT_PY), "-m", "lerobot.scripts.convert_dataset_v21_to_v30",
                              "--repo-id", "resteer/tiny", "--root", str(out), "--push-to-hub", "false"],
                             capture_output=True, text=True, timeout=600,
                             env={"HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
        assert res.returncode == 0, res.stderr[-3000:]
    check_loaded(load(out), src)


def test_export_refuses_a_dataset_without_images(tmp_path):
    write_logs(tmp_path)
    plain = tmp_path / "plain.rsd.zst"
    assert l2d.main(l2d.Args([str(tmp_path / "logs")], str(plain))) == 0
    import sys
    res = subprocess.run([sys.executable, str(ROOT / "tools" / "export_lerobot.py"), str(plain), "--out",
                          str(tmp_path / "x")], capture_output=True, text=True)
    assert res.returncode == 1 and "no camera frames" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_a_real_switch_rollout_recorded_with_cameras_exports(tmp_path):
    """SRBC's collection path with --cameras (evaluate.py --record plus srbc.keep_image) on a real sim
    publishing agentview and wrist every step; the expert is the policy; switch 3 -> 9 at step 6."""
    import sys
    import evaluate
    import srbc
    from conftest import bus_url, sim_daemon
    url, key = bus_url(), (3, 9, 6, 0)
    cells = tmp_path / "cells.json"
    cells.write_text(json.dumps([list(key)]))
    ev_args = evaluate.Args(out=str(tmp_path / "ev"), lcm_url=url, cells=str(cells), record=str(tmp_path / "logs"),
                            step_limit=120, discover_s=1.0)
    with sim_daemon(url, "--envs", 1, *l2d.sim_camera_args("agentview,wrist", 128)):
        pol = subprocess.Popen([sys.executable, str(ROOT / "tools" / "expert.py"), "--lcm-url", url],
                               stderr=subprocess.DEVNULL)
        try:
            ev = evaluate.connect(ev_args, tmp_path / "ev")
            l2d.subscribe_images(ev.bus, "agentview,wrist", lambda ch, data, img: srbc.keep_image(ev, ch, data, img))
            r = evaluate.run_rollouts(ev, [key])[0]
            ev.records_f.close()
        finally:
            pol.kill()
            pol.wait()
    assert r["success"]
    log = tmp_path / "logs" / evaluate.record_name(key)
    chans = [e.channel for e in lcmlog.read(str(log))]
    assert chans.count("RESTEER_IMAGE_AGENTVIEW") >= r["steps"] and chans.count("RESTEER_IMAGE_WRIST") >= r["steps"]
    info = srbc.build_dataset([{"round": 0, "source": 3, "target": 9, "k": 6, "repeat": 0, "log": str(log)}],
                              tmp_path / "srbc.rsd.zst", {"test": 1}, images=True)
    a, meta = dataset.load(str(tmp_path / "srbc.rsd.zst"))
    assert info["frames"] == len(a["step"]) == r["steps"] and meta["format_version"] == 2
    assert dataset.image(a, "wrist", 6).shape == (128, 128, 3) and dataset.cameras(a) == ["agentview", "wrist"]
    assert (a["task_id"][:6] == 3).all() and (a["task_id"][6:] == 9).all()
    if lerobot_available():
        out = export(tmp_path, tmp_path / "srbc.rsd.zst", "v3.0")
        got = load(out)
        assert got["len"] == r["steps"] and got["shape"]["image"] == [3, 224, 224]
        assert [i for i in range(1, got["len"]) if got["task"][i] != got["task"][i - 1]] == [6]
        assert got["task"][6] == meta["task_instructions"][9]
