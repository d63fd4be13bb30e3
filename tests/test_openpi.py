"""serve_policy --backend openpi against a protocol-conformant stand-in openpi server.

    cd /work/main && unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' \
        sh .venv/bin/python -m pytest -q tests/test_openpi.py

The stand-in speaks openpi's websocket protocol (openpi_client.msgpack_numpy; metadata first, then
one {"actions": ...} per request) and computes its actions from the request: actions[0][0] =
len(prompt) / 100, so a test can tell that the reply of *its* request reached the sim.
"""
import io
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import ROOT, TASKS, client, sim_daemon, wait_for

import websockets.sync.server
from openpi_client import image_tools, msgpack_numpy
from PIL import Image

import openpi_backend as ob
from cli import UserError
from simbus import ACTION, EVENT, SAMPLE_REPLY, SAMPLE_REQUEST
from resteer import (action_chunk_t, action_sample_reply_t, action_sample_request_t, event_t, image_t,
                     observation_t)

LIBERO_KEYS = {"observation/image", "observation/wrist_image", "observation/state", "prompt"}
DROID_MAP = ob.DROID_MAP
DROID_KEYS = {"observation/exterior_image_1_left", "observation/wrist_image_left", "observation/joint_position",
              "observation/gripper_position", "prompt"}   # openpi's examples/droid/main.py


class FakeOpenpi:
    """openpi's server side on 127.0.0.1 in a thread. mode: ok | nan | shape | text | drop (one-shot)."""

    def __init__(self, port: int = 0):
        self.requests, self.connections, self.mode = [], 0, "ok"
        self.server = websockets.sync.server.serve(self._handler, "127.0.0.1", port, compression=None,
                                                   max_size=None)
        self.port = self.server.socket.getsockname()[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def _handler(self, ws):
        self.connections += 1
        ws.send(msgpack_numpy.packb({"policy": "fake", "action_horizon": 10}))
        try:
            for msg in ws:
                if not self._answer(ws, msgpack_numpy.unpackb(msg)):
                    return
        except websockets.exceptions.ConnectionClosed:   # the client went away: fine
            pass

    def _answer(self, ws, req) -> bool:
        """Reply to one request as the mode says; False: close the connection."""
        self.requests.append(req)
        mode = self.mode
        if mode == "drop":         # vanish mid-request: no reply, connection closed
            self.mode = "ok"
            return False
        if mode == "text":         # what openpi does on an exception: a str traceback, then close
            ws.send("Traceback (most recent call last):\nValueError: boom")
            return False
        droid = "observation/joint_position" in req
        a = np.zeros((15, 8) if droid else (10, 7), np.float32)
        if not droid:
            a[:, 6] = -1.0                     # gripper open
        a[0, 0] = len(req.get("prompt", "")) / 100
        if mode == "nan":
            a[3, 2] = np.nan
        if mode == "shape":
            a = a[:, :6]
        ws.send(msgpack_numpy.packb({"actions": a, "server_timing": {"infer_ms": 1.0}}))
        return True

    def close(self):
        self.server.shutdown()
        self.thread.join(5)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Policy:
    def __init__(self, proc, path):
        self.proc, self.path = proc, path

    def errors(self):
        return [x for x in Path(self.path).read_text().splitlines() if ": error: " in x]

    def text(self):
        return Path(self.path).read_text()


@contextmanager
def policy(url, port, *extra):
    """tools/serve_policy.py --backend openpi as a subprocess, stderr to a file."""
    env = dict(os.environ, PYTHONPATH=f"{ROOT}:{ROOT / 'tools'}:{ROOT / 'build' / 'lcmgen' / 'python'}")
    err = tempfile.NamedTemporaryFile("w", suffix=".stderr", delete=False)
    proc = subprocess.Popen([sys.executable, str(ROOT / "tools" / "serve_policy.py"), "--backend", "openpi",
                             "--host", "127.0.0.1", "--port", str(port), "--lcm-url", url, "--run-s", "60",
                             "--camera-timeout-s", "10",   # frames come within ms; a loaded CI must not miss one
                             *map(str, extra)], env=env, stderr=err, stdout=subprocess.DEVNULL)
    p = Policy(proc, err.name)
    try:
        wait_for(lambda: "serving" in p.text() or proc.poll() is not None, 10, "policy start")
        assert proc.poll() is None, p.text()
        yield p
        assert proc.poll() is None, "serve_policy died:\n" + p.text()
    finally:
        proc.kill()
        proc.wait()
        err.close()
        os.unlink(err.name)


def listen(c):
    """Collect chunks, the policy's events and camera frames on the sim client's bus."""
    got = {"chunks": [], "events": [], "frames": {}}
    c.bus.subscribe(ACTION, action_chunk_t, lambda ch, m: got["chunks"].append(m))
    c.bus.subscribe(EVENT, event_t, lambda ch, e: e.sim_id == "policy" and got["events"].append(e))
    for cam in ("AGENTVIEW", "WRIST"):
        c.bus.subscribe("RESTEER_IMAGE_" + cam, image_t,
                        lambda ch, m: got["frames"].__setitem__((m.camera, m.episode_id, m.step), m))
    return got


def advanced(c, env, step, timeout_s=10.0):
    return c.wait(lambda: (n := c.obs.get(env)) is not None and n.step >= step and n,
                  f"env {env} to reach step {step}", timeout_s)


SIM_CAMERAS = ("--cameras", "agentview,wrist", "--camera-hz", 20, "--camera-size", 64)


# ---------------------------------------------------------------------------- (a) LIBERO round trip
def test_libero_round_trip_through_the_sim(url):
    with FakeOpenpi() as srv, sim_daemon(url, *SIM_CAMERAS), policy(url, srv.port) as pol:
        c = client(url)
        got = listen(c)
        o = c.reset(0, seed=3, instruction=TASKS[3])
        advanced(c, 0, 15)
        req = srv.requests[0]
        assert set(req) == LIBERO_KEYS and req["prompt"] == TASKS[3]
        for k in ("observation/image", "observation/wrist_image"):
            assert req[k].dtype == np.uint8 and req[k].shape == (224, 224, 3)
        s = req["observation/state"]
        assert s.dtype == np.float32 and s.shape == (8,)
        assert np.allclose(s[:3], o.eef_pos, atol=1e-6)
        assert np.allclose(s[3:6], ob._axis_angle(o.eef_quat), atol=1e-5)
        assert np.allclose(s[6:], [o.gripper_opening_m / 2, -o.gripper_opening_m / 2], atol=1e-7)
        # the image is the frame of the observation's own episode and step, flipped, resized with padding
        f = got["frames"][("agentview", o.episode_id, 0)]
        want = image_tools.resize_with_pad(np.asarray(Image.open(io.BytesIO(f.data)).convert("RGB"))[:, ::-1],
                                           224, 224)
        assert np.array_equal(req["observation/image"], want)
        assert len(srv.requests) >= 3 and {r["prompt"] for r in srv.requests} == {TASKS[3]}
        first = [ch for ch in got["chunks"] if ch.obs_step == 0][0]
        assert (first.horizon, first.dim, first.n_execute) == (10, 7, 5)
        assert abs(first.actions[0][0] - len(TASKS[3]) / 100) < 1e-6
        assert [ch.obs_step for ch in got["chunks"]][:3] == [0, 5, 10]
        # a CMI sample request at a live state: N requests per instruction, with that state's frames
        replies = []
        c.bus.subscribe(SAMPLE_REPLY, action_sample_reply_t, lambda ch, m: replies.append(m))
        r = action_sample_request_t()
        r.utime, r.requester, r.request_id, r.observation = 1, "test", 77, c.obs[0]
        r.n_instructions, r.instructions, r.n_samples, r.seed = 2, [TASKS[0], TASKS[9]], 3, 0
        n0 = len(srv.requests)
        c.bus.publish(SAMPLE_REQUEST, r)
        rep = c.wait(lambda: replies and replies[0], "the sample reply", 10)
        assert rep.error == "" and (rep.horizon, rep.dim, rep.n_values) == (10, 7, 2 * 3 * 70)
        a = np.asarray(rep.actions).reshape(2, 3, 10, 7)
        assert np.allclose(a[:, :, 0, 0], [[len(TASKS[0]) / 100] * 3, [len(TASKS[9]) / 100] * 3], atol=1e-6)
        # (the episode keeps running meanwhile: its own chunk requests carry TASKS[3])
        assert [q["prompt"] for q in srv.requests[n0:] if q["prompt"] != TASKS[3]] == [TASKS[0]] * 3 + [TASKS[9]] * 3
        assert pol.errors() == [] and not got["events"]
        assert "connected to openpi server" in pol.text()


# ---------------------------------------------------------------------------- (b) DROID-shaped map
def _obs(step=4):
    o = observation_t()
    o.sim_id, o.env_id, o.episode_id, o.step, o.instruction = "s", 1, 9, step, "put the bowl on the stove"
    o.n_joints, o.joint_pos, o.joint_vel = 7, [0.1 * i for i in range(7)], [0.0] * 7
    o.gripper_opening_m, o.eef_pos, o.eef_quat = 0.02, [0.4, 0.0, 0.3], [0.0, 1.0, 0.0, 0.0]
    return o


def _frame(o, camera, w, h, jpeg, step=None):
    img = image_t()
    img.sim_id, img.env_id, img.episode_id, img.step, img.camera = o.sim_id, o.env_id, o.episode_id, \
        o.step if step is None else step, camera
    rgb = np.full((h, w, 3), 200, np.uint8)
    img.width, img.height = w, h
    if jpeg:
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="JPEG")
        img.encoding, img.data = image_t.JPEG, buf.getvalue()
    else:
        img.encoding, img.data = image_t.RAW_RGB, rgb.tobytes()
    img.size = len(img.data)
    return img


def test_droid_map_reaches_the_server_with_droid_shapes(tmp_path):
    path = tmp_path / "droid.json"
    path.write_text(json.dumps(DROID_MAP))
    with FakeOpenpi() as srv:
        b = ob.OpenpiBackend(SimpleNamespace(openpi_map=str(path), host="127.0.0.1", port=srv.port,
                                             openpi_timeout_s=5.0, policy_id="t"))
        assert b.cameras == ["exterior_1_left", "wrist"] and (b.dim, b.action_space) == (8, action_chunk_t.JOINT_VELOCITY)
        assert b.n_execute == 8 and ob.load_map("droid") == ob.load_map(str(path))   # the built-in map is the same
        o = _obs()
        with pytest.raises(ValueError, match="no camera frames"):
            b.request(o)
        b.images.add("", _frame(o, "exterior_1_left", 96, 64, jpeg=False))    # not square: padded
        b.images.add("", _frame(o, "wrist", 80, 80, jpeg=True))
        out = b.chunks([o], [0])
        assert out.shape == (1, 15, 8) and abs(out[0, 0, 0] - len(o.instruction) / 100) < 1e-6
        req = srv.requests[-1]
        assert set(req) == DROID_KEYS and req["prompt"] == o.instruction
        for k in ("observation/exterior_image_1_left", "observation/wrist_image_left"):
            assert req[k].dtype == np.uint8 and req[k].shape == (224, 224, 3)
        ext = req["observation/exterior_image_1_left"]
        assert ext[:30].max() == 0 and ext[-30:].max() == 0 and ext[112, 112, 0] == 200   # letterboxed
        jp, gp = req["observation/joint_position"], req["observation/gripper_position"]
        assert jp.dtype == np.float32 and jp.shape == (7,) and np.allclose(jp, o.joint_pos)
        assert gp.dtype == np.float32 and gp.shape == (1,) and np.isclose(gp[0], 0.75)   # 0.02 of 0.08 m open
        # N samples = N requests per instruction, with that instruction as the prompt
        n0 = len(srv.requests)
        a = b.samples(o, ["a", "bb"], 3, seed=0)
        assert a.shape == (2, 3, 15, 8) and np.allclose(a[:, :, 0, 0], [[0.01] * 3, [0.02] * 3])
        assert [r["prompt"] for r in srv.requests[n0:]] == ["a"] * 3 + ["bb"] * 3
        # a frame of a later step is not used for this one; an earlier one is, as a fallback
        assert b.images.get(_obs(step=3)) is None and b.images.get(_obs(step=6), stale_ok=True) is not None
        b.conn.close()


def test_map_and_reply_checks():
    with pytest.raises(UserError, match="unknown state"):
        ob.load_map(_write({"inputs": {"s": {"state": ["elbow"]}}}))
    with pytest.raises(UserError, match="exactly one"):
        ob.load_map(_write({"inputs": {"s": {"camera": "wrist", "text": "instruction"}}}))
    with pytest.raises(UserError, match="n_execute .* must be an int >= 1"):
        ob.load_map(_write({"outputs": {"n_execute": 0}}))
    m = ob.load_map("")
    assert set(m["inputs"]) == LIBERO_KEYS and m["outputs"] == {"action_space": "eef_delta", "dim": 7, "n_execute": 5}
    assert ob.load_map("libero") == m and ob.load_map("droid")["outputs"]["n_execute"] == 8
    ok = np.zeros((10, 7))
    ok[0, 0] = 1.0005
    assert ob.check_reply({"actions": ok}, 7)[0, 0] == 1.0          # within 1e-3: clipped
    for bad, why in ((np.full((10, 7), 1.01), "outside"), (np.zeros((10, 8)), "shape"),
                     (np.zeros(7), "shape"), (np.full((10, 7), np.inf), "non-finite")):
        with pytest.raises(ob.BadReply, match=why):
            ob.check_reply({"actions": bad}, 7)
    with pytest.raises(ob.BadReply, match="without 'actions'"):
        ob.check_reply({"action": ok}, 7)
    assert np.allclose(ob._axis_angle([0.0, 1.0, 0.0, 0.0]), [np.pi, 0, 0])
    assert np.allclose(ob._axis_angle([1.0, 0.0, 0.0, 0.0]), 0)


def _write(d):
    f = tempfile.NamedTemporaryFile("w", suffix=".json", delete=False)
    json.dump(d, f)
    f.close()
    return f.name


# ---------------------------------------------------------------------------- (c)-(e) failures
def test_unreachable_server_one_error_then_recovers(url):
    port = free_port()
    with sim_daemon(url, *SIM_CAMERAS), policy(url, port) as pol:
        c = client(url)
        got = listen(c)
        c.reset(0, seed=5, instruction=TASKS[7])
        c.wait(lambda: got["events"], "the policy's ERROR event", 5)
        time.sleep(1.5)                         # several retries with backoff, still one report
        c.bus.handle(0.05)
        assert len(pol.errors()) == 1 and "unreachable" in pol.errors()[0], pol.text()
        assert len(got["events"]) == 1 and got["events"][0].type == event_t.ERROR
        assert c.obs[0].step == 0 and pol.proc.poll() is None
        with FakeOpenpi(port) as srv:           # the server appears: the episode gets going
            advanced(c, 0, 10)
            assert srv.requests[0]["prompt"] == TASKS[7]
            assert len(pol.errors()) == 1, pol.text()


def test_disconnect_mid_run_reconnects(url):
    with FakeOpenpi() as srv, sim_daemon(url, *SIM_CAMERAS), policy(url, srv.port) as pol:
        c = client(url)
        got = listen(c)
        c.reset(0, seed=6, instruction=TASKS[0])
        advanced(c, 0, 5)
        srv.mode = "drop"
        advanced(c, 0, 25)
        assert srv.connections == 2 and srv.mode == "ok"
        assert len(pol.errors()) == 1 and "disconnected" in pol.errors()[0], pol.text()
        assert [e.type for e in got["events"]] == [event_t.ERROR]
        assert pol.text().count("connected to openpi server") == 2


def test_malformed_replies_are_errors_not_crashes(url):
    with FakeOpenpi() as srv, sim_daemon(url, "--envs", 3, *SIM_CAMERAS), policy(url, srv.port) as pol:
        c = client(url)
        got = listen(c)
        for env, (mode, why) in enumerate((("nan", "non-finite"), ("shape", "shape"), ("text", "server error"))):
            srv.mode = mode
            c.reset(env, seed=10 + env, instruction=TASKS[3])
            wait_for(lambda: len(pol.errors()) > env, 5, f"the {mode} error")
            assert why in pol.errors()[env] and f"/{env} step 0" in pol.errors()[env]
        c.wait(lambda: len(got["events"]) == 3, "3 ERROR events", 5)
        assert [e.env_id for e in got["events"]] == [0, 1, 2]
        srv.mode = "ok"                          # the sim re-publishes waiting observations: served now
        for env in range(3):
            advanced(c, env, 10)
        assert len(pol.errors()) == 3 and pol.proc.poll() is None


# ---------------------------------------------------------------------------- (b) DROID round trip
def test_droid_round_trip_through_the_droid_kitchen_sim(url):
    """--openpi-map droid against the droid_kitchen scene: DROID keys and shapes reach the server, its
    15 x 8 joint-velocity replies move the arm, and the map's open-loop horizon 8 is the n_execute."""
    with FakeOpenpi() as srv, sim_daemon(url, "--scene", "droid_kitchen", "--cameras", "exterior_1_left,wrist",
                                         "--camera-hz", 15, "--camera-size", 64), \
            policy(url, srv.port, "--openpi-map", "droid") as pol:
        c = client(url)
        got = listen(c)
        o = c.reset(0, seed=1, instruction="close the oven")
        advanced(c, 0, 17)
        req = srv.requests[0]
        assert set(req) == DROID_KEYS and req["prompt"] == "close the oven"
        for k in ("observation/exterior_image_1_left", "observation/wrist_image_left"):
            assert req[k].dtype == np.uint8 and req[k].shape == (224, 224, 3) and req[k].max() > 0
        assert np.allclose(req["observation/joint_position"], o.joint_pos, atol=1e-6)
        first = [ch for ch in got["chunks"] if ch.obs_step == 0][0]
        assert (first.horizon, first.dim, first.n_execute) == (15, 8, 8)
        assert first.action_space == action_chunk_t.JOINT_VELOCITY
        assert [ch.obs_step for ch in got["chunks"]][:3] == [0, 8, 16]
        assert not [e for e in c.events if e.type == event_t.REJECTED_INPUT] and pol.errors() == []
