"""The Slurm job-array script (tools/slurm_eval.sh), without Slurm: its syntax, the shard arguments it
computes for each array index, the merge's shard list, the submit step's two sbatch calls (a fake
sbatch on PATH), and one error line for a missing index or an index past the count."""
import os
import subprocess

from conftest import ROOT

SCRIPT = ROOT / "tools" / "slurm_eval.sh"


def run(*args, env=None, dry=True):
    e = {**os.environ, **(env or {}), **({"DRY_RUN": "1"} if dry else {})}
    for k in ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT", "RESTEER_SHARDS"):
        if k not in (env or {}):
            e.pop(k, None)
    return subprocess.run(["bash", str(SCRIPT), *args], env=e, capture_output=True, text=True, timeout=30)


def test_script_parses():
    assert subprocess.run(["bash", "-n", str(SCRIPT)], capture_output=True).returncode == 0


def test_each_array_index_runs_its_own_shard_on_its_own_port():
    ports = set()
    for i in range(4):
        r = run("shard", "ckpt/base/policy", "base", "runs/slurm", "--single-task", "5",
                env={"SLURM_ARRAY_TASK_ID": str(i), "SLURM_ARRAY_TASK_COUNT": "4"})
        assert r.returncode == 0, r.stderr
        words = r.stdout.split()
        assert words[1] == "tools/compare_policies.py" and words[-2:] == ["--single-task", "5"]
        at = lambda flag: words[words.index(flag) + 1]   # noqa: E731
        assert at("--shard") == f"{i}/4" and at("--out") == f"runs/slurm/shard-{i}"
        assert at("--checkpoints") == "ckpt/base/policy" and at("--labels") == "base"
        ports.add(int(at("--private-port")))
    assert len(ports) == 4 and all(1024 <= p < 65536 for p in ports)


def test_merge_lists_every_shard_in_order():
    r = run("merge", "ckpt/base/policy", "base", "runs/slurm", env={"RESTEER_SHARDS": "3"})
    assert r.returncode == 0, r.stderr
    words = r.stdout.split()
    assert words[1] == "tools/merge_eval.py"
    assert words[2:] == [f"runs/slurm/shard-{i}/base" for i in range(3)] + ["--out", "runs/slurm/base"]


def test_submit_makes_the_array_and_a_dependent_merge(tmp_path):
    fake = tmp_path / "sbatch"
    fake.write_text("#!/bin/sh\necho \"$@\" >> %s/calls\necho 4242\n" % tmp_path)
    fake.chmod(0o755)
    r = run("submit", "3", "ckpt/base/policy", "base", "runs/slurm", env={"PATH": f"{tmp_path}:{os.environ['PATH']}"},
            dry=False)
    assert r.returncode == 0, r.stderr
    calls = (tmp_path / "calls").read_text().splitlines()
    assert len(calls) == 2
    assert "--array=0-2" in calls[0] and "RESTEER_SHARDS=3" in calls[0] and calls[0].endswith(
        "shard ckpt/base/policy base runs/slurm")
    assert "--dependency=afterok:4242" in calls[1] and calls[1].endswith("merge ckpt/base/policy base runs/slurm")
    assert f"RESTEER_ROOT={ROOT}" in calls[0]


def test_bad_indices_and_arguments_give_one_error_line():
    cases = [(("shard", "c", "l", "o"), {}, "SLURM_ARRAY_TASK_ID is not set"),
             (("shard", "c", "l", "o"), {"SLURM_ARRAY_TASK_ID": "4", "SLURM_ARRAY_TASK_COUNT": "4"}, "not below"),
             (("submit", "0", "c", "l", "o"), {}, "positive integer"),
             (("merge", "c", "l", "o"), {}, "RESTEER_SHARDS"),
             (("bogus",), {}, "unknown mode")]
    for args, env, msg in cases:
        r = run(*args, env=env)
        assert r.returncode == 1 and r.stderr.startswith("error: ") and msg in r.stderr, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1
