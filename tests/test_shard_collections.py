"""--shard I/N of the heavy collections (tools/collect_demos.py, tools/steergen.py): the shards' keys are
disjoint and cover the run, N shards joined with --merge-shards give the unsharded run's dataset byte for
byte, a resume into another shard's (or an unsharded) directory and bad specs are refused with one error."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, bus_url, sim_daemon

import collect_demos
import log_to_dataset
import shards
import steergen
from cli import UserError

TASKS2 = "put_bowl_on_plate,turn_on_stove"          # tasks 3 and 9
SG = dict(pairs="3-9,9-3", steps="10:30:10", sim_id="test-sim", envs=2)   # 4 bridges


def demo_args(out, **kw):
    return collect_demos.Args(out=str(out), per_task=2, tasks=TASKS2, sim_id="test-sim", **kw)


def dataset_bytes(inputs, out) -> bytes:
    log_to_dataset.main(log_to_dataset.Args(inputs=[str(i) for i in inputs], out=str(out)))
    return Path(out).read_bytes()


def manifest(d) -> dict:
    return json.loads((Path(d) / "manifest.json").read_text())


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One sim: the unsharded demo run and its 2 shards, then steergen on its dataset, unsharded and 2 shards."""
    d = tmp_path_factory.mktemp("shards")
    url = bus_url()
    with sim_daemon(url, "--envs", 2):
        for name, spec in (("full", ""), ("s0", "0/2"), ("s1", "1/2")):
            assert collect_demos.main(demo_args(d / "demos" / name, lcm_url=url, shard=spec)) == 0
        dataset_bytes([d / "demos" / "full"], d / "demos.rsd.zst")
        for name, spec in (("full", ""), ("s0", "0/2"), ("s1", "1/2")):
            args = steergen.Args(demos=str(d / "demos.rsd.zst"), out=str(d / "sg" / name), lcm_url=url, shard=spec, **SG)
            assert steergen.main(args) == 0
    return d


def test_collect_demos_shards_merge_to_the_unsharded_dataset(runs):
    full, s0, s1 = (manifest(runs / "demos" / n) for n in ("full", "s0", "s1"))
    k0, k1 = set(s0["episodes"]), set(s1["episodes"])
    assert len(full["episodes"]) == 4 and not k0 & k1 and k0 | k1 == set(full["episodes"])
    jobs = [(n, collect_demos.seeds.demo(0, t, k)) for n, t in (("put_bowl_on_plate", 3), ("turn_on_stove", 9))
            for k in range(2)]
    assert [str(s) for _, s in shards.take(jobs, "1/2")] == sorted(k1, key=int) and s1["shard"]["spec"] == "1/2"
    assert s0["shard"]["keys_sha256"] == s1["shard"]["keys_sha256"] == shards.keys_sha256(jobs)
    assert "shard" not in full and full["config"]["shard"] == ""
    # join (any order; no sim needed: nothing is left to run), then the usual converter
    merged = runs / "demos" / "merged"
    args = demo_args(merged, merge_shards=f"{runs / 'demos' / 's1'},{runs / 'demos' / 's0'}")
    assert collect_demos.main(args) == 0
    assert manifest(merged)["episodes"] == full["episodes"]
    ref = dataset_bytes([runs / "demos" / "full"], runs / "full.rsd.zst")
    assert dataset_bytes([merged], runs / "merged.rsd.zst") == ref
    # the merged directory is an ordinary unsharded output: the unsharded command resumes it with nothing to do
    assert collect_demos.main(demo_args(merged)) == 0
    assert dataset_bytes([merged], runs / "merged2.rsd.zst") == ref


def test_steergen_shards_merge_to_the_unsharded_dataset(runs):
    full, s0, s1 = (manifest(runs / "sg" / n) for n in ("full", "s0", "s1"))
    k0, k1 = set(s0["bridges"]), set(s1["bridges"])
    assert full["planned"] == 4 and s0["planned"] == s1["planned"] == 2 and s0["complete"] and s1["complete"]
    assert not k0 & k1 and k0 | k1 == set(full["bridges"])
    assert s0["shard"]["plan_sha256"] == s1["shard"]["plan_sha256"] and s0["shard"]["plan_bridges"] == 4
    assert not (runs / "sg" / "s0" / "steergen.rsd.zst").exists()      # the selection is over all bridges
    assert any(b["kept"] for b in full["bridges"].values())
    merged = runs / "sg" / "merged"
    kw = dict(SG, demos=str(runs / "demos.rsd.zst"))
    args = steergen.Args(out=str(merged), merge_shards=f"{runs / 'sg' / 's0'},{runs / 'sg' / 's1'}", **kw)
    assert steergen.main(args) == 0
    assert (merged / "steergen.rsd.zst").read_bytes() == (runs / "sg" / "full" / "steergen.rsd.zst").read_bytes()
    m = manifest(merged)
    assert m["bridges"] == full["bridges"] and m["selection"] == full["selection"] and m["complete"]
    assert steergen.main(steergen.Args(out=str(merged), **kw)) == 0     # an ordinary unsharded output
    assert manifest(merged)["bridges"] == full["bridges"]


def test_resume_into_another_shards_dir_is_refused(runs):
    demos = runs / "demos"
    with pytest.raises(UserError, match=r"made with --shard 0/2, this run has --shard 1/2; use another --out"):
        collect_demos.main(demo_args(demos / "s0", shard="1/2"))
    with pytest.raises(UserError, match=r"made with --shard 0/2, this run has no --shard"):
        collect_demos.main(demo_args(demos / "s0"))
    with pytest.raises(UserError, match=r"made with no --shard, this run has --shard 0/2"):
        collect_demos.main(demo_args(demos / "full", shard="0/2"))
    kw = dict(SG, demos=str(runs / "demos.rsd.zst"))
    with pytest.raises(UserError, match=r"made with --shard 1/2, this run has --shard 0/2; use another --out"):
        steergen.main(steergen.Args(out=str(runs / "sg" / "s1"), shard="0/2", **kw))
    with pytest.raises(UserError, match=r"made with no --shard, this run has --shard 1/2"):
        steergen.main(steergen.Args(out=str(runs / "sg" / "full"), shard="1/2", **kw))
    # merges: every shard once, all of this run
    with pytest.raises(UserError, match="want each of the 2 shards once; missing 1/2"):
        collect_demos.main(demo_args(runs / "m1", merge_shards=str(demos / "s0")))
    with pytest.raises(UserError, match="one was not sharded"):
        collect_demos.main(demo_args(runs / "m2", merge_shards=f"{demos / 's0'},{demos / 'full'}"))
    with pytest.raises(UserError, match=r"other settings \(steps\)"):
        steergen.main(steergen.Args(out=str(runs / "m3"), merge_shards=f"{runs / 'sg' / 's0'},{runs / 'sg' / 's1'}",
                                    **dict(kw, steps="10:40:10")))
    # from the command line: one error line, nothing run (no sim on this bus)
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "collect_demos.py"), "--out", str(demos / "s0"),
                        "--per-task", "2", "--tasks", TASKS2, "--shard", "1/2", "--lcm-url", bus_url()],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and r.stderr.startswith("error: "), r.stderr
    assert "made with --shard 0/2" in r.stderr


@pytest.mark.parametrize("spec", ["1/1", "2/2", "-1/3", "x", "1/0", "0/2/1", "1/", " /2"])
def test_bad_shard_specs_are_refused(spec, tmp_path):
    for args in (collect_demos.Args(out=str(tmp_path), shard=spec),
                 steergen.Args(demos=str(ROOT / "README.md"), out=str(tmp_path), shard=spec)):
        with pytest.raises(UserError, match=r"^--shard "):
            args.check()


def test_good_shard_specs_and_the_cli_error_line(tmp_path):
    for spec in ("", "0/1", "1/2", "3/4"):
        collect_demos.Args(out=str(tmp_path), shard=spec).check()
        steergen.Args(demos=str(ROOT / "README.md"), out=str(tmp_path), shard=spec).check()
    for tool, extra in (("collect_demos", []), ("steergen", ["--demos", str(ROOT / "README.md")])):
        r = subprocess.run([sys.executable, str(ROOT / "tools" / f"{tool}.py"), "--out", str(tmp_path), *extra,
                            "--shard", "2/2"], capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert r.returncode != 0 and r.stderr == "error: --shard '2/2': want 0 <= I < N <= 10000\n", (tool, r.stderr)
    assert shards.check_complete("--merge-shards", ["1/3", "0/3", "2/3"]) == 3
    with pytest.raises(UserError, match="given twice 0/2"):
        shards.check_complete("--merge-shards", ["0/2", "0/2"])
    with pytest.raises(UserError, match="different counts"):
        shards.check_complete("--merge-shards", ["0/2", "1/3"])
