"""Record a real switched episode (daemon with cameras + scripted expert) and render it."""
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from conftest import ROOT, TASKS, bus_url, sim_daemon

import render_episode
import record_episode
from cli import UserError

STEP_LIMIT = 40
SWITCH_STEP = 8
CAMERA_PX = 64
SOURCE, TARGET = "put the bowl on the plate", "put the bowl on the stove"


@pytest.fixture(scope="module")
def episode_log(tmp_path_factory):
    """One recorded episode: switch at SWITCH_STEP, STEP_LIMIT steps, agentview + wrist at 20 Hz."""
    assert SOURCE in TASKS and TARGET in TASKS
    url = bus_url()
    log = tmp_path_factory.mktemp("render") / "ep.lcmlog.zst"
    with sim_daemon(url, "--cameras", "agentview,wrist", "--camera-hz", "20", "--camera-size", CAMERA_PX):
        expert = subprocess.Popen([sys.executable, str(ROOT / "tools" / "expert.py"), "--lcm-url", url,
                                   "--sim-id", "test-sim", "--run-s", "60"], stderr=subprocess.DEVNULL)
        try:
            summary = record_episode.main(record_episode.Args(
                out=str(log), instruction=SOURCE, switch_to=TARGET, switch_step=SWITCH_STEP, seed=3,
                step_limit=STEP_LIMIT, lcm_url=url, sim_id="test-sim", timeout_s=15))
        finally:
            expert.kill()
            expert.wait()
    assert summary["steps"] == STEP_LIMIT and summary["instruction"] == TARGET
    assert summary["images"] == 2 * (STEP_LIMIT + 1)  # steps 0..STEP_LIMIT, two cameras
    return log


def frames_of(path):
    im = Image.open(path)
    out = []
    for i in range(im.n_frames):
        im.seek(i)
        out.append(np.asarray(im.convert("RGB")).astype(int))
    return out


def near(px, rgb, tol=30):
    return bool(np.all(np.abs(np.asarray(px) - rgb) <= tol))


def test_render_marks_the_switch(episode_log, tmp_path):
    gif = tmp_path / "ep.gif"
    s = render_episode.main(render_episode.Args(log=str(episode_log), out=str(gif), switch_mark_s=0.5))
    assert s["switches"] == [[SWITCH_STEP]] and s["cameras"] == [["agentview", "wrist"]]
    frames = frames_of(gif)
    assert len(frames) == STEP_LIMIT + 1 == s["frames"]
    h, w, _ = frames[0].shape
    b = render_episode.BORDER_PX
    assert w == 2 * CAMERA_PX + 2 * b and (s["width"], s["height"]) == (w, h) and h > CAMERA_PX + 2 * b
    mark_steps = int(0.5 * render_episode.CONTROL_HZ)
    for step, f in enumerate(frames):   # one frame per step: frame index == step
        marked = SWITCH_STEP <= step < SWITCH_STEP + mark_steps
        want = render_episode.SWITCH_RGB if marked else render_episode.BORDER_RGB
        for y, x in [(1, 1), (h - 2, w - 2), (h // 2, 1), (h - 2, w // 2)]:  # corners and edges of the border
            assert near(f[y, x], want), (step, (y, x), f[y, x], want)
    # the camera area really holds the rendered scene (not a blank canvas), and it moves
    cam = lambda f: f[h - b - CAMERA_PX:h - b, b:b + CAMERA_PX]  # noqa: E731 - agentview, bottom left
    assert cam(frames[0]).std() > 10 and np.abs(cam(frames[-1]) - cam(frames[0])).mean() > 1


def test_side_by_side_and_camera_choice(episode_log, tmp_path):
    gif = tmp_path / "two.gif"
    s = render_episode.main(render_episode.Args(log=str(episode_log), side_by_side=str(episode_log),
                                                labels="base,ReSteer", cameras="agentview", out=str(gif)))
    frames = frames_of(gif)
    panel_w = CAMERA_PX + 2 * render_episode.BORDER_PX
    assert len(frames) == STEP_LIMIT + 1 and frames[0].shape[1] == 2 * panel_w
    f = frames[SWITCH_STEP]
    assert near(f[1, 1], render_episode.SWITCH_RGB) and near(f[1, panel_w + 1], render_episode.SWITCH_RGB)
    assert near(frames[0][1, panel_w + 1], render_episode.BORDER_RGB)
    with pytest.raises(UserError, match="2 names for 1 episodes"):
        render_episode.main(render_episode.Args(log=str(episode_log), labels="a,b", out=str(gif)))
    with pytest.raises(UserError, match="camera.*nosuch"):
        render_episode.main(render_episode.Args(log=str(episode_log), cameras="nosuch", out=str(gif)))


def test_truncated_log_is_a_clear_error(episode_log, tmp_path):
    cut = tmp_path / "cut.lcmlog.zst"
    data = episode_log.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "cut.gif"
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "render_episode.py"), "--log", str(cut),
                        "--out", str(out)], capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1, r.stderr
    assert lines[0].startswith("error: ") and "truncated" in lines[0] and str(cut) in lines[0]
    assert not out.exists() and r.stdout == ""


def test_record_without_a_policy_says_so(tmp_path):
    url = bus_url()
    out = tmp_path / "none.lcmlog.zst"
    with sim_daemon(url):
        with pytest.raises(UserError, match="stuck at step 0.*policy process"):
            record_episode.main(record_episode.Args(out=str(out), step_limit=20, lcm_url=url,
                                                    sim_id="test-sim", timeout_s=1.5))
        with pytest.raises(UserError, match="unknown instruction 'fly'"):
            record_episode.main(record_episode.Args(out=str(out), switch_to="fly", switch_step=5,
                                                    lcm_url=url, sim_id="test-sim"))
    assert not out.exists()


def test_mp4_or_a_clear_error(episode_log, tmp_path):
    import importlib.util
    import shutil
    mp4 = tmp_path / "ep.mp4"
    args = render_episode.Args(log=str(episode_log), out="", mp4=str(mp4))
    if shutil.which("ffmpeg") is None and importlib.util.find_spec("cv2") is None:
        with pytest.raises(UserError, match="MP4 needs ffmpeg"):
            render_episode.main(args)
        assert not mp4.exists() and not list(tmp_path.iterdir())  # no temp file left behind
    else:
        s = render_episode.main(args)
        assert s["mp4_encoder"] in ("ffmpeg", "opencv") and mp4.read_bytes()[4:8] == b"ftyp"
