"""tools/ray_eval.py: two shards as Ray tasks on a local 2-CPU Ray instance merge into the summary.json an
unsharded compare_policies.py run writes, byte for byte; a shard whose process is killed mid-run is retried
by Ray, resumes its directory, and the merge is still byte-identical. Skipped without `make ray`."""
import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

ray = pytest.importorskip("ray")

from conftest import ROOT  # noqa: E402

import ray_eval  # noqa: E402

GRID = dict(sources="3,9", targets="3,9", envs=2, threads=1)   # quick grid: 2 x 2 pairs x 5 switch steps = 20
CKPT, LABEL = "ckpt/base/policy", "base"


def flags(**kw):
    return [x for k, v in kw.items() for x in (f"--{k.replace('_', '-')}", str(v))]


@pytest.fixture(scope="module")
def unsharded(tmp_path_factory):
    """The unsharded run, started at once and run concurrently with the Ray runs (its own private bus)."""
    out = tmp_path_factory.mktemp("ray") / "full"
    port = ray_eval.PORT_BASE + (os.getpid() + ray_eval.PORT_SPAN // 2) % ray_eval.PORT_SPAN   # not a shard's
    p = subprocess.Popen([sys.executable, str(ROOT / "tools" / "compare_policies.py"), "--checkpoints", CKPT,
                          "--labels", LABEL, "--out", str(out), *flags(private_port=port, **GRID)], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    state = {}

    def summary() -> bytes:
        if "err" not in state:
            state["err"] = p.communicate(timeout=600)[1]
        assert p.returncode == 0, state["err"][-2000:]
        return (out / LABEL / "summary.json").read_bytes()
    try:
        yield summary
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        if ray.is_initialized():
            ray.shutdown()


def test_two_ray_shards_merge_to_the_unsharded_summary(unsharded, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    args = ray_eval.Args(checkpoint=CKPT, label=LABEL, shards=2, out=str(tmp_path / "ray"), num_cpus=2, **GRID)
    args.check()
    try:
        assert ray_eval.main(args) == 0
    finally:
        if ray.is_initialized():
            ray.shutdown()
    out, err = capsys.readouterr()
    assert out.startswith("steerability (j != i):")
    for i in range(2):
        assert f"ray_eval: shard {i}/2 started (attempt 1" in err and f"ray_eval: shard {i}/2 finished" in err
    assert "failed" not in err
    assert (tmp_path / "ray" / LABEL / "summary.json").read_bytes() == unsharded()


def compare_pid(shard_out) -> int | None:
    """The pid of the compare_policies.py process whose --out is shard_out (by its command line)."""
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            argv = open(f"/proc/{pid}/cmdline", "rb").read().split(b"\0")
        except OSError:
            continue
        if any(a.endswith(b"compare_policies.py") for a in argv) and str(shard_out).encode() in argv:
            return int(pid)
    return None


def test_a_killed_shard_is_retried_and_the_merge_is_unchanged(unsharded, tmp_path):
    out = tmp_path / "ray"
    cmd = [sys.executable, str(ROOT / "tools" / "ray_eval.py"), "--checkpoint", CKPT, "--label", LABEL,
           "--shards", "2", "--out", str(out), "--num-cpus", "2", *flags(**GRID)]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = {}

    def kill_shard_1():   # SIGKILL shard 1's compare_policies.py once it has recorded a rollout
        rollouts = out / "shard-1" / LABEL / "rollouts.jsonl"
        t_end = time.time() + 400
        while time.time() < t_end and p.poll() is None:
            pid = compare_pid(out / "shard-1")
            if pid and rollouts.exists() and rollouts.read_text().strip():
                os.kill(pid, signal.SIGKILL)
                killed["pid"] = pid
                return
            time.sleep(0.05)
    watcher = threading.Thread(target=kill_shard_1, daemon=True)
    watcher.start()
    try:
        stdout, err = p.communicate(timeout=600)   # generous: a loaded machine starts torch slowly
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    watcher.join(5)
    assert p.returncode == 0, err[-3000:]
    assert killed, "shard 1 finished before it could be killed"
    assert "ray_eval: shard 1/2 failed (exit -9, attempt 1): Ray retries it" in err, err
    assert "ray_eval: shard 1/2 started (attempt 2" in err and "ray_eval: shard 1/2 finished" in err
    assert "ray_eval: shard 0/2 started (attempt 2" not in err
    assert stdout.startswith("steerability (j != i):")
    assert (out / LABEL / "summary.json").read_bytes() == unsharded()
    resumed = (out / "shard-1" / "ray_eval.log").read_text()
    done = [int(x) for x in re.findall(r"rollouts \((\d+) done\)", resumed)]
    assert resumed.count("compare: evaluating") == 2 and len(done) == 2, resumed[-2000:]
    assert done[0] == 0 and done[1] >= 1, done   # the retry resumed the killed attempt's rollouts
