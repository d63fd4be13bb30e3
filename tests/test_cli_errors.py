"""Bad command-line values, every tool: one `error:` line on stderr, exit != 0, no traceback, fast.

    unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' sh \
        .venv/bin/python -m pytest -q tests/test_cli_errors.py

Each case runs the tool as a subprocess from the repository root. The parse-time cases need no bus
(they fail before opening one); the two after-discovery cases (--sims, task indices against the
sim's own count) run against real sims on a private udpm port.
"""
import subprocess
import sys
import time

import pytest
from conftest import ROOT, SIM, bus_url, client, sim_daemon

PY = sys.executable
NOPE = "/proc/nope/x"          # a directory that cannot be created
MISSING = "/nonexistent/file"  # a file that does not exist
FILE = "README.md"             # an existing file (where any readable file will do)


def tool(name, *argv):
    return [PY, str(ROOT / "tools" / f"{name}.py"), *argv]


def sim(*argv):
    return [str(SIM), "--lcm-url", "memq://", *argv]


# (argv, fragment of the one stderr line)
CASES = [
    # serve_policy
    (tool("serve_policy", "--threads", "-1"), "--threads must be in [1, 256], got -1"),
    (tool("serve_policy", "--threads", "abc"), "argument --threads: invalid int value: 'abc'"),
    (tool("serve_policy", "--checkpoint", "ckpt/nope"), "--checkpoint ckpt/nope: no policy checkpoint"),
    (tool("serve_policy", "--backend", "tpu"), "--backend 'tpu': want one of local, openpi"),
    (tool("serve_policy", "--backend", "openpi", "--port", "0"), "--port must be in [1, 65535]"),
    (tool("serve_policy", "--n-execute", "-2"), "--n-execute must be >= 0"),
    (tool("serve_policy", "--run-s", "-1"), "--run-s must be >= 0"),
    (tool("serve_policy", "--answer", "later"), "--answer 'later'"),
    (tool("serve_policy", "--bogus"), "unrecognized arguments: --bogus"),
    # evaluate
    (tool("evaluate", "--repeats", "-1"), "--repeats must be in [1, 100], got -1"),
    (tool("evaluate", "--switch-steps", "abc"), "--switch-steps 'abc': want start:stop:stride"),
    (tool("evaluate", "--switch-steps", "10:0:-5"), "--switch-steps 10:0:-5: want start >= 0 and stride > 0"),
    (tool("evaluate", "--switch-steps", "10:0:5"), "--switch-steps 10:0:5: no steps"),
    (tool("evaluate", "--switch-steps", "0:400:50"), "switch step 350 is not below --step-limit 300"),
    (tool("evaluate", "--steps", "0:100:5"), "unrecognized arguments: --steps"),
    (tool("evaluate", "--seed", "281474"), "--seed must be in [0, 281473], got 281474"),
    (tool("evaluate", "--layout-purpose", "demo"), "--layout-purpose 'demo': want one of eval, srbc"),
    (tool("evaluate", "--out", NOPE), f"--out {NOPE}: cannot write there"),
    (tool("evaluate", "--sources", "99"), "--sources 99: no task 99"),
    (tool("evaluate", "--targets", "1,x"), "--targets '1,x': 'x' is not a task index"),
    (tool("evaluate", "--targets", "2,2"), "task 2 given twice"),
    (tool("evaluate", "--cells", MISSING), f"--cells {MISSING}: no such file"),
    (tool("evaluate", "--record", NOPE), f"--record {NOPE}: cannot write there"),
    (tool("evaluate", "--discover-s", "-1"), "--discover-s must be >= 0"),
    (tool("evaluate", "--sim-timeout-s", "nan"), "--sim-timeout-s must be a finite number"),
    (tool("evaluate", "--sims", "a,,b"), "--sims 'a,,b': want a comma list of sim ids"),
    # expert
    (tool("expert", "--run-s", "-1"), "--run-s must be >= 0, got -1.0"),
    (tool("expert", "--seed", "-3"), "--seed must be >= 0"),
    (tool("expert", "--answer", "sometimes"), "--answer 'sometimes'"),
    # collect_demos
    (tool("collect_demos", "--per-task", "-3"), "--per-task must be in [1, 1000], got -3"),
    (tool("collect_demos", "--scene", "nosuch"), "--scene nosuch: unknown scene (known: libero_goal, droid_kitchen)"),
    (tool("collect_demos", "--tasks", "fly"), "--tasks: unknown task 'fly'"),
    (tool("collect_demos", "--envs", "0"), "--envs must be in [1, 4096]"),
    (tool("collect_demos", "--out", NOPE), f"--out {NOPE}: cannot write there"),
    # compare_policies
    (tool("compare_policies", "--checkpoints", "ckpt/base,ckpt/nope", "--labels", "a,b"),
     "--checkpoints ckpt/nope: no policy checkpoint"),
    (tool("compare_policies", "--checkpoints", "ckpt/base,ckpt/base", "--labels", "a"), "must pair up"),
    (tool("compare_policies", "--labels", "x,x"), "labels must differ"),
    (tool("compare_policies", "--sources", "12"), "--sources 12: no task 12"),
    (tool("compare_policies", "--envs", "-4"), "--envs must be in [1, 4096]"),
    # cmi
    (tool("cmi"), "give exactly one state source"),
    (tool("cmi", "--log", MISSING, "--checkpoint", "ckpt/base"), f"--log {MISSING}: no such file"),
    (tool("cmi", "--listen", "--checkpoint", "ckpt/nope"), "--checkpoint ckpt/nope: no policy checkpoint"),
    (tool("cmi", "--listen", "--via-bus", "--steps", "5:5"), "--steps 5:5: no steps"),
    (tool("cmi", "--listen", "--via-bus", "--samples", "1"), "--samples must be in [2, 4096]"),
    (tool("cmi", "--listen", "--via-bus", "--instructions-from", "ckpt/nope"), "--instructions-from ckpt/nope"),
    (tool("cmi", "--listen", "--via-bus", "--low-fraction", "0"), "--low-fraction must be in (0, 1]"),
    (tool("cmi", "--listen", "--via-bus", "--out", NOPE), f"--out {NOPE}: cannot write there"),
    # cmi_vs_steerability
    (tool("cmi_vs_steerability"), "need at least 3 runs"),
    (tool("cmi_vs_steerability", "--runs", "a=ckpt/base:/nope,b=ckpt/base:/nope,c=ckpt/base:/nope"),
     "--runs a /nope/summary.json: no such file"),
    (tool("cmi_vs_steerability", "--runs", "a=ckpt/nope:/x,b=ckpt/base:/x,c=ckpt/base:/x"),
     "--runs a ckpt/nope: no policy checkpoint"),
    (tool("cmi_vs_steerability", "--runs", "a=c:/x,a=c:/x,b=c:/x"), "labels must differ"),
    # dataset
    (tool("dataset"), "the following arguments are required: path"),
    (tool("dataset", MISSING), f"path {MISSING}: no such file"),
    (tool("dataset", FILE, "--from-switch", NOPE + "/a.rsd.zst"), "--from-switch"),
    # demo
    (tool("scripted_demo", "--task", "fly"), "--task: unknown task 'fly'"),
    (tool("scripted_demo", "--frame-every", "0"), "--frame-every must be > 0"),
    (tool("scripted_demo", "--camera-size", "5"), "--camera-size must be in [16, 2048]"),
    (tool("scripted_demo", "--out", NOPE), f"--out {NOPE}: cannot write there"),
    # inject
    (tool("inject"), "give exactly one of: an instruction, --schedule FILE, --interactive"),
    (tool("inject", "turn on the stove", "--at-step", "-5"), "--at-step and --env must be >= 0 (or -1)"),
    (tool("inject", "--schedule", MISSING), f"--schedule {MISSING}: no such file"),
    (tool("inject", "9", "--wait-s", "0"), "--wait-s must be > 0"),
    # log_to_dataset
    (tool("log_to_dataset", MISSING, "--out", "/tmp/x.rsd.zst"), f"input {MISSING}: no such file or directory"),
    (tool("log_to_dataset", FILE), "the following arguments are required: --out"),
    (tool("log_to_dataset", FILE, "--out", NOPE + ".rsd.zst"), "--out"),
    (tool("log_to_dataset", FILE, "--out", "/tmp/x.rsd.zst", "--source", "web"), "argument --source: invalid choice"),
    # record_episode
    (tool("record_episode", "--switch-to", "turn on the stove"), "--switch-to needs --switch-step >= 1"),
    (tool("record_episode", "--switch-to", "turn on the stove", "--switch-step", "400"),
     "--switch-step 400 is not before --step-limit 300"),
    (tool("record_episode", "--env", "-1"), "--env must be >= 0"),
    (tool("record_episode", "--out", NOPE + "/e.lcmlog"), "--out"),
    # render_episode
    (tool("render_episode"), "--log LOG is required"),
    (tool("render_episode", "--log", MISSING), f"--log {MISSING}: no such file"),
    (tool("render_episode", "--log", FILE, "--speed", "0"), "--speed must be > 0"),
    (tool("render_episode", "--log", FILE, "--scale", "0"), "--scale must be in [1, 16]"),
    (tool("render_episode", "--log", FILE, "--labels", "a,b"), "--labels has 2 names for 1 episodes"),
    # resteer_loop (imports torch: a few cases)
    (tool("resteer_loop", "--preset", "huge"), "--preset 'huge': one of smoke, quick, full"),
    (tool("resteer_loop", "--per-task", "-5"), "--per-task must be in [1, 1000], got -5"),
    (tool("resteer_loop", "--eval-steps", "10:0:-5", "--eval-quick", "0"), "--eval-steps 10:0:-5"),
    (tool("resteer_loop", "--srbc-band", "0.9:0.2"), "--srbc-band 0.9:0.2: want 0 <= lo <= hi <= 1"),
    # robot_bridge
    (tool("robot_bridge", "--workspace-m", "1,2,3"), "--workspace-m: want 6 comma-separated numbers"),
    (tool("robot_bridge", "--jpeg-quality", "0"), "--jpeg-quality in [1, 100]"),
    (tool("robot_bridge", "--run-s", "-1"), "--run-s must be >= 0"),
    (tool("robot_bridge", "--backend", "ur5"), "--backend 'ur5': want one of droid, fake"),
    # srbc (imports torch: a few cases)
    (tool("srbc"), "--init CHECKPOINT is required"),
    (tool("srbc", "--init", "ckpt/nope", "--eval", "x"), "--init ckpt/nope: no policy checkpoint"),
    (tool("srbc", "--init", "ckpt/base", "--eval", "/nope"), "--eval /nope/rollouts.jsonl: no such file"),
    (tool("srbc", "--init", "ckpt/base", "--cmi", FILE, "--attempts", "0"), "--attempts must be in [1, 100]"),
    # steer_scores
    (tool("steer_scores"), "the following arguments are required: summaries"),
    (tool("steer_scores", "base=" + MISSING), f"summary {MISSING}: no such file"),
    # steergen
    (tool("steergen", "--demos", MISSING), f"--demos {MISSING}: no such file"),
    (tool("steergen", "--demos", FILE, "--steps", "10:0"), "--steps 10:0: no steps"),
    (tool("steergen", "--demos", FILE, "--pairs", "3-3"), "bad pair (3, 3) in --pairs"),
    (tool("steergen", "--demos", FILE, "--select", "cmi"), "--select cmi needs --tuples"),
    (tool("steergen", "--demos", FILE, "--envs", "0"), "--envs must be in [1, 4096]"),
    # train_bc (imports torch: a few cases)
    (tool("train_bc"), "--out is required"),
    (tool("train_bc", "--out", "/tmp/cli-errors-never", "--data", MISSING), f"--data {MISSING}: no such file"),
    (tool("train_bc", "--out", "/tmp/cli-errors-never", "--data", FILE, "--steps", "0"), "--steps must be > 0"),
    (tool("train_bc", "--out", "/tmp/cli-errors-never", "--data", FILE, "--init", "ckpt/nope"),
     "--init ckpt/nope: no policy checkpoint"),
    # build/resteer-sim
    (sim("--scene", "nosuch"), "--scene nosuch: unknown scene (known: libero_goal, droid_kitchen)"),
    (sim("--envs", "0"), "--envs must be a number in [1, 4096], got '0'"),
    (sim("--threads", "1.5"), "--threads must be an integer in [1, 256], got '1.5'"),
    (sim("--bogus"), "unknown option '--bogus'"),
    (sim("--envs"), "option '--envs' needs a value"),
    (sim("--scene-dir", "/nonexistent"), "--scene-dir /nonexistent: no readable"),
    (sim("--bench-replay", MISSING), f"--bench-replay {MISSING}: no such readable file"),
]


def run_case(argv, timeout_s=30.0):
    t0 = time.time()
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    return r, time.time() - t0


def one_error_line(r, fragment):
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode != 0, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert fragment in lines[0], lines[0]


def case_id(case):
    argv = case[0]
    name = "resteer-sim" if argv[0] == str(SIM) else argv[1].rsplit("/", 1)[-1][:-3]
    rest = argv[3:] if argv[0] == str(SIM) else argv[2:]
    return f"{name} {' '.join(rest)}"[:60]


@pytest.mark.parametrize("argv,fragment", CASES, ids=[case_id(c) for c in CASES])
def test_bad_value_is_one_error_line(argv, fragment):
    r, wall = run_case(argv)
    one_error_line(r, fragment)
    assert wall < 20.0, f"took {wall:.1f} s"   # catches hangs; the 5 s target is for a quiet machine


def test_checkpoint_run_directory_loads_its_policy():
    """--checkpoint DIR takes a training run directory (DIR/policy) and says which it loaded."""
    r, _ = run_case(tool("serve_policy", "--checkpoint", "ckpt/base", "--run-s", "0.1", "--lcm-url", "memq://"))
    assert r.returncode == 0, r.stderr
    loaded = [ln for ln in r.stderr.splitlines() if ln.startswith("loaded checkpoint")]
    assert loaded == ["loaded checkpoint ckpt/base/policy (--checkpoint ckpt/base)"], r.stderr


# ---------------------------------------------------------------------------- after discovery (netns)
@pytest.fixture(scope="module")
def two_sims():
    """A libero_goal sim (test-sim) and a droid_kitchen sim (droid) on one private bus."""
    url = bus_url()
    with sim_daemon(url), sim_daemon(url, "--scene", "droid_kitchen", sim_id="droid"):
        client(url, "test-sim")
        client(url, "droid")
        yield url


def test_unknown_sim_id_is_an_error_after_discovery(two_sims, tmp_path):
    r, wall = run_case(tool("evaluate", "--lcm-url", two_sims, "--sims", "nosuch", "--discover-s", "1.5",
                            "--out", str(tmp_path / "ev")))
    one_error_line(r, "--sims nosuch: no such sim on the bus after 1.5 s (seen: droid, test-sim)")
    assert wall < 20.0


def test_task_index_beyond_the_sims_tasks_is_an_error_after_discovery(two_sims, tmp_path):
    r, wall = run_case(tool("evaluate", "--lcm-url", two_sims, "--sims", "droid", "--sources", "5",
                            "--discover-s", "1.5", "--out", str(tmp_path / "ev")))
    one_error_line(r, "--sources 5: no task 5 (the sims have 4 tasks, 0-3)")
    assert wall < 20.0
