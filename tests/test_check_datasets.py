"""tools/check_datasets.py on a fake checkpoint: each recorded training dataset present and matching,
present but different, or missing; the exit code and the one error line."""
import hashlib
import json
import subprocess
import sys

import pytest
from conftest import ROOT

import check_datasets
from cli import UserError

TOOL = [sys.executable, str(ROOT / "tools" / "check_datasets.py")]


def fake_checkpoint(tmp_path, files: dict) -> str:
    """ckpt/policy/config.json recording files {path: bytes} (paths relative to tmp_path), none written."""
    ckpt = tmp_path / "ckpt" / "policy"
    ckpt.mkdir(parents=True)
    datasets = [dict(path=p, sha256=hashlib.sha256(b).hexdigest(), episodes=1, frames=2, weight=1.0)
                for p, b in files.items()]
    (ckpt / "config.json").write_text(json.dumps(dict(format="x", info=dict(datasets=datasets))))
    return str(ckpt)


@pytest.fixture
def ckpt(tmp_path):
    path = fake_checkpoint(tmp_path, {"data/a.rsd.zst": b"a" * 100, "data/sub/b.rsd.zst": b"b",
                                      "data/c.rsd.zst": b"c"})
    (tmp_path / "data" / "sub").mkdir(parents=True)
    (tmp_path / "data" / "a.rsd.zst").write_bytes(b"a" * 100)          # matches
    (tmp_path / "data" / "sub" / "b.rsd.zst").write_bytes(b"B")        # present, different
    return path                                                         # data/c.rsd.zst missing


def test_rows_say_present_and_matches(tmp_path, ckpt):
    rows = check_datasets.check(ckpt, str(tmp_path))
    assert [(r.path, r.present, r.matches) for r in rows] == [
        ("data/a.rsd.zst", True, True), ("data/sub/b.rsd.zst", True, False), ("data/c.rsd.zst", False, None)]
    assert rows[0].sha256 == hashlib.sha256(b"a" * 100).hexdigest()


def test_all_match_exits_0(tmp_path):
    path = fake_checkpoint(tmp_path, {"d/x.rsd.zst": b"x", "d/y.rsd.zst": b"y"})
    (tmp_path / "d").mkdir()
    for n in "xy":
        (tmp_path / "d" / f"{n}.rsd.zst").write_bytes(n.encode())
    r = subprocess.run(TOOL + [str(tmp_path / "ckpt"), "--root", str(tmp_path)], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert [line.split("\t") for line in r.stdout.splitlines()] == [
        ["d/x.rsd.zst", hashlib.sha256(b"x").hexdigest(), "yes", "yes"],
        ["d/y.rsd.zst", hashlib.sha256(b"y").hexdigest(), "yes", "yes"]]
    assert check_datasets.main(check_datasets.Args(checkpoint=path, root=str(tmp_path))) == 0


def test_mismatch_and_missing_exit_1_with_one_error_line(tmp_path, ckpt):
    r = subprocess.run(TOOL + [ckpt], capture_output=True, text=True, timeout=30, cwd=tmp_path)  # root: the cwd
    assert r.returncode == 1
    assert [line.split("\t")[2:] for line in r.stdout.splitlines()] == [["yes", "yes"], ["yes", "no"], ["no", "-"]]
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert "missing: data/c.rsd.zst" in lines[0] and "differs from the recorded one: data/sub/b.rsd.zst" in lines[0]
    with pytest.raises(UserError, match="missing: data/c.rsd.zst"):
        check_datasets.main(check_datasets.Args(checkpoint=ckpt, root=str(tmp_path)))


def test_only_missing(tmp_path):
    path = fake_checkpoint(tmp_path, {"gone.rsd.zst": b"g"})
    with pytest.raises(UserError) as e:
        check_datasets.main(check_datasets.Args(checkpoint=path, root=str(tmp_path)))
    assert "missing: gone.rsd.zst" in str(e.value) and "differs" not in str(e.value)


def test_a_checkpoint_without_datasets_is_refused(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"info": {}}))
    r = subprocess.run(TOOL + [str(tmp_path)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and r.stdout == "" and "records no training datasets" in r.stderr
    r = subprocess.run(TOOL + [str(tmp_path / "nope")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and len(r.stderr.splitlines()) == 1 and "no policy checkpoint" in r.stderr


def test_bundled_checkpoint_records_the_make_data_datasets():
    """`make data` checks ckpt/steergen/policy: the four datasets it makes are the ones recorded there."""
    paths = [d["path"] for d in check_datasets.recorded(str(ROOT / "ckpt" / "steergen" / "policy"))]
    make = (ROOT / "Makefile").read_text()
    assert paths and all(f"{p}:" in make for p in paths), paths
