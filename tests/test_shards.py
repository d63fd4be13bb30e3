"""Sharded evaluation: two shards, each with its own sim and policy on its own bus, merge into the
summary an unsharded run writes (byte for byte); shards never hear each other; the merge refuses
shards of different runs, mixed provenance, overlapping or foreign keys, and reports missing ones."""
import json
import shutil
import subprocess
import sys

import pytest
from conftest import ROOT, bus_url, sim_daemon

import evaluate
import merge_eval
import procs
import shards
from cli import UserError

GRID = dict(sources="3,9", targets="3,9", switch_steps="0:30:10", repeats=1, discover_s=1.5, give_up_s=120)
N_KEYS = 12


def eval_cmd(url, out, *extra):
    return [sys.executable, str(ROOT / "tools" / "evaluate.py"), "--out", str(out), "--lcm-url", url,
            *[f"--{k.replace('_', '-')}={v}" for k, v in GRID.items()], *extra]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An unsharded run and its two shards, all at once, each on its own private bus."""
    tmp = tmp_path_factory.mktemp("shards")
    urls = [bus_url() for _ in range(3)]
    jobs = [(urls[0], tmp / "full", "full", ()), (urls[1], tmp / "s0", "sim-a", ("--shard", "0/2")),
            (urls[2], tmp / "s1", "sim-b", ("--shard", "1/2"))]
    with sim_daemon(urls[0], "--envs", 2, sim_id="full"), sim_daemon(urls[1], "--envs", 2, sim_id="sim-a"), \
            sim_daemon(urls[2], "--envs", 2, sim_id="sim-b"):
        pols = [procs.start_policy(u, ROOT / "ckpt" / "base" / "policy", stderr=subprocess.DEVNULL) for u in urls]
        try:
            ps = [subprocess.Popen(eval_cmd(u, out, *extra), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                  for u, out, _, extra in jobs]
            for p in ps:
                _, err = p.communicate(timeout=400)
                assert p.returncode == 0, err[-2000:]
        finally:
            for p in pols:
                procs.stop(p, kill=True)
    return tmp


def test_two_shards_merge_to_the_unsharded_summary_byte_for_byte(runs, capsys):
    s0, s1 = (json.loads((runs / d / evaluate.SHARD).read_text()) for d in ("s0", "s1"))
    assert len(s0["keys"]) + len(s1["keys"]) == N_KEYS and not {tuple(k) for k in s0["keys"]} & {tuple(k) for k in s1["keys"]}
    assert s0["grid_sha256"] == s1["grid_sha256"] and s0["count"] == 2
    shard_summary = json.loads((runs / "s0" / "summary.json").read_text())
    assert shard_summary["num_rollouts"] == 6 and shard_summary["config"]["shard"] == "0/2"
    assert merge_eval.main(merge_eval.Args([str(runs / "s1"), str(runs / "s0")], str(runs / "merged"))) == 0
    assert (runs / "merged" / "summary.json").read_bytes() == (runs / "full" / "summary.json").read_bytes()
    assert capsys.readouterr().out.startswith("steerability (j != i):")
    strip = lambda r: {k: v for k, v in r.items() if k not in ("sim_id", "env_id", "attempt")}   # noqa: E731
    full = {(r["source"], r["target"], r["k"], r["repeat"]): strip(r) for r in map(json.loads, open(runs / "full" / "rollouts.jsonl"))}
    merged = [strip(json.loads(x)) for x in open(runs / "merged" / "rollouts.jsonl")]
    assert merged == [full[k] for k in evaluate.grid(evaluate.Args(**{k: v for k, v in GRID.items()
                                                                       if k in ("sources", "targets", "switch_steps", "repeats")}), 10)[0]]
    prov = json.loads((runs / "merged" / "provenance.json").read_text())
    assert set(prov["sims"]) == {"sim-a", "sim-b"} and len(prov["merged_from"]) == 2


def test_shards_on_one_host_do_not_hear_each_other(runs):
    for d, own in (("s0", "sim-a"), ("s1", "sim-b")):
        stats = json.loads((runs / d / "run_stats.json").read_text())
        assert stats["sims_heard"] == [own] and stats["foreign_rejections"] == 0
        assert {json.loads(x)["sim_id"] for x in open(runs / d / "rollouts.jsonl")} == {own}


def copy(runs, tmp_path, name):
    shutil.copytree(runs / name, tmp_path / name)
    return tmp_path / name


def refused(dirs, out, match):
    with pytest.raises(UserError, match=match):
        merge_eval.main(merge_eval.Args([str(d) for d in dirs], str(out)))
    assert not (out / "summary.json").exists()


def test_merge_reports_missing_keys_and_writes_nothing(runs, tmp_path, capsys):
    s1 = copy(runs, tmp_path, "s1")
    lines = (s1 / "rollouts.jsonl").read_text().splitlines(keepends=True)
    (s1 / "rollouts.jsonl").write_text("".join(lines[:-2]))
    refused([runs / "s0", s1], tmp_path / "m", "unfinished")
    assert "2 of 6 rollouts not run" in capsys.readouterr().err


def test_merge_refuses_overlapping_and_foreign_keys(runs, tmp_path):
    s1 = copy(runs, tmp_path, "s1")
    (s1 / "rollouts.jsonl").write_text((s1 / "rollouts.jsonl").read_text() + open(runs / "s0" / "rollouts.jsonl").readline())
    refused([runs / "s0", s1], tmp_path / "m", "overlapping keys")
    refused([s1, runs / "s0"], tmp_path / "m", "overlapping keys")   # given in any order


def test_merge_refuses_mixed_provenance_settings_and_shard_sets(runs, tmp_path):
    s1 = copy(runs, tmp_path, "s1")
    p = json.loads((s1 / "provenance.json").read_text())
    p["policy"]["weights_sha256"] = "0" * 64
    (s1 / "provenance.json").write_text(json.dumps(p))
    refused([runs / "s0", s1], tmp_path / "m", "mixed provenance")
    s1b = copy(runs, tmp_path / "b", "s1")
    c = json.loads((s1b / "config.json").read_text())
    c["seed"] = 3
    (s1b / "config.json").write_text(json.dumps(c))
    refused([runs / "s0", s1b], tmp_path / "m", "not shards of one run")
    refused([runs / "s0", runs / "s0"], tmp_path / "m", "given twice")
    refused([runs / "s0"], tmp_path / "m", "shards 1/2 missing")
    refused([runs / "full"], tmp_path / "m", "no shard.json")


def test_a_shard_directory_resumes_only_its_own_shard(runs, tmp_path):
    s0 = copy(runs, tmp_path, "s0")
    cfg = json.loads((s0 / "config.json").read_text())
    with pytest.raises(UserError, match="other settings"):
        evaluate.resume_config(s0, {**cfg, "shard": "1/2"})
    with pytest.raises(UserError, match="other settings"):
        evaluate.resume_config(s0, {k: v for k, v in cfg.items() if k != "shard"})
    evaluate.resume_config(s0, {**cfg, "lcm_url": "udpm://239.255.76.67:7999?ttl=0"})   # another bus: the same run


def test_shard_specs_and_partition():
    keys = list(range(11))
    parts = [shards.take(keys, f"{i}/3") for i in range(3)]
    assert parts == [[0, 3, 6, 9], [1, 4, 7, 10], [2, 5, 8]] and shards.interleave(parts) == keys
    assert shards.take(keys, "") == keys and shards.take(keys, "0/1") == keys
    for bad in ("2/2", "-1/3", "x", "1/0", "1"):
        with pytest.raises(UserError, match="--shard"):
            shards.parse("--shard", bad)


def test_a_killed_parent_leaves_no_child_behind(tmp_path):
    """procs starts sims and policies with PR_SET_PDEATHSIG: a shard killed with SIGKILL takes them along
    (a retried shard would otherwise share its bus with the dead one's orphans)."""
    import os
    import time
    script = tmp_path / "parent.py"
    script.write_text("import sys, time\nsys.path.insert(0, %r)\nimport procs\n"
                      "p = procs._popen(['sleep', '60'])\nprint(p.pid, flush=True)\ntime.sleep(60)\n" % str(ROOT / "tools"))
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    parent.kill()
    parent.wait()
    t_end = time.time() + 5
    while time.time() < t_end and os.path.exists(f"/proc/{child}") and \
            open(f"/proc/{child}/stat").read().split()[2] != "Z":
        time.sleep(0.05)
    assert not os.path.exists(f"/proc/{child}") or open(f"/proc/{child}/stat").read().split()[2] == "Z"
