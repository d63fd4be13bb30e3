"""Your own Python policy (tools/policy_api.py) through serve_policy.py --policy module:Class: an
evaluation and a CMI run on the toy policy (policy/examples/toy_policy.py), provenance naming it, and
the error cases (bad spec, import error, no infer, malformed or failing output, no sample)."""
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from conftest import ROOT, TASKS, bus_url, client, sim_daemon, wait_for

import policy_api
from simbus import SAMPLE_REPLY, SAMPLE_REQUEST

from resteer import action_sample_reply_t, action_sample_request_t

TOY = "policy.examples.toy_policy:ToyPolicy"
TOY_FILE = ROOT / "policy" / "examples" / "toy_policy.py"
ENV = dict(os.environ, PYTHONPATH=f"{ROOT}:{ROOT / 'tools'}:{ROOT / 'build' / 'lcmgen' / 'python'}")

# prompts pick what goes wrong: TASKS[i] -> MODES[i]; any other prompt gets a valid chunk
BAD = '''
import numpy as np
TASKS = {tasks!r}
MODES = ["nan", "shape", "dtype", "raise"]

class Bad:
    def __init__(self, scale=1.0):
        self.scale = scale

    def infer(self, obs):
        mode = MODES[TASKS.index(obs["prompt"])] if obs["prompt"] in TASKS[:4] else "ok"
        a = np.zeros((6, 7), np.float32)
        if mode == "nan":
            a[2, 1] = np.nan
        if mode == "shape":
            a = np.zeros((6, 5))
        if mode == "dtype":
            a = np.full((6, 7), "x")
        if mode == "raise":
            raise RuntimeError("the policy fell over")
        return {{"actions": a if mode == "dtype" else a * self.scale}}
'''


@contextmanager
def serve(url, *extra):
    """serve_policy.py --policy ... on url; yields (proc, stderr text getter)."""
    err = tempfile.NamedTemporaryFile("w", suffix=".stderr", delete=False)
    proc = subprocess.Popen([sys.executable, str(ROOT / "tools" / "serve_policy.py"), "--lcm-url", url,
                             "--run-s", "120", *map(str, extra)], cwd=ROOT, env=ENV, stderr=err,
                            stdout=subprocess.DEVNULL)
    text = lambda: Path(err.name).read_text()  # noqa: E731
    try:
        wait_for(lambda: "serving" in text() or proc.poll() is not None, 20, "policy start")
        assert proc.poll() is None, text()
        yield proc, text
        assert proc.poll() is None, "serve_policy died:\n" + text()
    finally:
        proc.kill()
        proc.wait()
        err.close()
        os.unlink(err.name)


def tool(name, *args, timeout=120):
    return subprocess.run([sys.executable, str(ROOT / "tools" / name), *map(str, args)], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, timeout=timeout)


def test_toy_policy_evaluation_and_cmi_through_the_bus(tmp_path):
    url = bus_url()
    with sim_daemon(url, "--envs", 2), serve(url, "--policy", TOY, "--camera-timeout-s", 0.5) as (_, text):
        cmi_out = tmp_path / "cmi"
        cmi = {}   # CMI on the evaluation's live states, sampled by the same policy process
        t = threading.Thread(target=lambda: cmi.setdefault("r", tool(
            "cmi.py", "--listen", "--via-bus", "--lcm-url", url, "--steps", "0:30:10", "--samples", 8,
            "--max-states", 3, "--idle-s", 60, "--no-plots", "--out", cmi_out)))
        t.start()
        out = tmp_path / "eval"
        r = tool("evaluate.py", "--out", out, "--lcm-url", url, "--sources", 3, "--targets", "3,9",
                 "--switch-steps", "0:30:10", "--repeats", 1, "--step-limit", 60, "--discover-s", 1.5,
                 "--sim-timeout-s", 3, "--stall-timeout-s", 30)
        t.join(90)
        assert r.returncode == 0, r.stderr[-3000:]
        assert cmi["r"].returncode == 0, cmi["r"].stderr[-3000:]
        assert ": error: " not in text(), text()
    s = json.loads((out / "summary.json").read_text())
    assert s["num_rollouts"] == 6
    p = s["provenance"]["policy"]
    assert p["backend"] == "python" and p["checkpoint"] == TOY and p["n_execute"] == 5
    assert p["weights_sha256"] == hashlib.sha256(TOY_FILE.read_bytes()).hexdigest()
    c = json.loads((cmi_out / "cmi_summary.json").read_text())
    assert c["overall"]["states"] == 3 and len(c["config"]["instructions"]) == 10
    assert c["overall"]["cmi"] > 0.05   # the toy's chunk depends on the prompt: the instruction tells a lot


def test_cmi_via_the_bus_equals_in_process(tmp_path):
    log = ROOT / "data" / "demos" / "open_middle_drawer" / "000000.lcmlog.zst"
    common = ("--log", log, "--steps", "0:30:10", "--samples", 6, "--no-plots")
    url = bus_url()
    with serve(url, "--policy", TOY, "--camera-timeout-s", 0.3):   # no camera frames: no image keys
        bus = tool("cmi.py", *common, "--via-bus", "--lcm-url", url, "--out", tmp_path / "bus")
    local = tool("cmi.py", *common, "--policy", str(TOY_FILE) + ":ToyPolicy", "--out", tmp_path / "local")
    assert bus.returncode == 0 and local.returncode == 0, bus.stderr[-2000:] + local.stderr[-2000:]
    states = lambda d: (tmp_path / d / "cmi_states.jsonl").read_text().splitlines()[1:]  # noqa: E731
    assert len(states("bus")) == 3 and states("bus") == states("local")


def test_toy_policy_contract():
    pol = policy_api.load_policy_class(str(TOY_FILE) + ":ToyPolicy", {"horizon": 4})
    obs = {"observation/state": np.array([0, 0, 1.0, 0, 0, 0, 0.04, -0.04], np.float32), "prompt": TASKS[0]}
    a = pol.infer(obs)["actions"]
    assert a.shape == (4, 7) and np.array_equal(a, pol.infer(obs)["actions"])   # deterministic
    s = pol.sample(obs, 5, seed=7)
    assert s.shape == (5, 4, 7) and np.array_equal(s, pol.sample(obs, 5, seed=7))
    assert not np.array_equal(s, pol.sample(obs, 5, seed=8)) and np.abs(s).max() <= 1
    assert isinstance(pol, policy_api.Policy)


def test_start_up_errors_are_one_line(tmp_path):
    (tmp_path / "broken.py").write_text("import no_such_module_here\n")
    (tmp_path / "noinfer.py").write_text("class P:\n    def act(self, obs):\n        return {}\n")
    url = bus_url()
    cases = [(("--policy", "no-colon"), "want module:Class or path/to/file.py:Class"),
             (("--policy", f"{tmp_path}/broken.py:P"), "cannot import"),
             (("--policy", "no_such_pkg.mod:P"), "No module named 'no_such_pkg'"),
             (("--policy", f"{tmp_path}/noinfer.py:P"), "has no infer(obs) method"),
             (("--policy", f"{tmp_path}/noinfer.py:Q"), "has no Q"),
             (("--policy", TOY, "--policy-kwargs", "{bad"), "--policy-kwargs: not JSON"),
             (("--policy", TOY, "--policy-kwargs", '{"nope": 1}'), "unexpected keyword argument 'nope'"),
             (("--policy", TOY, "--backend", "openpi"), "--policy")]
    for args, want in cases:
        r = tool("serve_policy.py", "--lcm-url", url, "--run-s", 1, *args, timeout=30)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 1 and len(lines) == 1 and lines[0].startswith("error: ") and want in lines[0], \
            (args, r.stderr)


def test_bad_output_is_that_observations_error_and_serving_goes_on(tmp_path):
    bad = tmp_path / "bad_policy.py"
    bad.write_text(BAD.format(tasks=TASKS))
    url = bus_url()
    with sim_daemon(url, "--envs", 4), serve(url, "--policy", f"{bad}:Bad", "--policy-kwargs", '{"scale": 1}',
                                            "--camera-timeout-s", 0.3) as (_, text):
        c = client(url)
        for env in range(4):
            c.reset(env, seed=env + 1, instruction=TASKS[env])
        errors = lambda: [x for x in text().splitlines() if ": error: " in x]  # noqa: E731
        wait_for(lambda: len(errors()) >= 4, 20, "four error lines")
        got = " | ".join(errors())
        for want in ("non-finite actions", "actions of shape (6, 5), want (horizon, 7)", "dtype <U1, want numbers",
                     "infer() raised RuntimeError: the policy fell over"):
            assert want in got, got
        time.sleep(1.5)   # re-published observations: still one line per env and episode
        assert len(errors()) == 4, errors()
        # the process still serves: a good prompt runs, and a sample request is refused with a reason
        c.reset(0, seed=9, instruction=TASKS[6])
        c.wait(lambda: (o := c.obs.get(0)) is not None and o.instruction == TASKS[6] and o.step >= 12 and o,
               "env 0 to run", 20)
        replies = []
        c.bus.subscribe(SAMPLE_REPLY, action_sample_reply_t, lambda ch, m: replies.append(m))
        r = action_sample_request_t()
        r.utime, r.requester, r.request_id, r.observation = 1, "test", 5, c.obs[0]
        r.n_instructions, r.instructions, r.n_samples, r.seed = 2, [TASKS[6], TASKS[7]], 3, 0
        c.bus.publish(SAMPLE_REQUEST, r)
        rep = c.wait(lambda: replies and replies[0], "the sample reply", 10)
        assert "has no sample(obs, n, seed)" in rep.error and rep.n_values == 0
