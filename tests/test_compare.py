"""tools/compare_policies.py: the demo's side-by-side evaluation through real processes."""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import compare_policies  # noqa: E402
import pytest  # noqa: E402
from cli import UserError  # noqa: E402


def test_same_checkpoint_twice_gives_identical_columns(tmp_path, capsys):
    """Two labels of one checkpoint: the evaluations are deterministic, so every difference is 0."""
    ck = str(ROOT / "ckpt" / "base" / "policy")
    args = compare_policies.Args(checkpoints=f"{ck},{ck}", labels="a,b", out=str(tmp_path),
                                 sources="3", targets="3,4", envs=4)
    assert compare_policies.main(args) == 0
    table = capsys.readouterr().out
    assert table.startswith("| metric | a | b | Δ b |")
    ra = [json.loads(x) for x in (tmp_path / "a" / "rollouts.jsonl").read_text().splitlines()]
    rb = [json.loads(x) for x in (tmp_path / "b" / "rollouts.jsonl").read_text().splitlines()]
    key = lambda r: (r["source"], r["target"], r["k"], r["repeat"])  # noqa: E731
    assert len(ra) == 10 and sorted((key(r), r["success"], r["steps"]) for r in ra) == \
        sorted((key(r), r["success"], r["steps"]) for r in rb)
    deltas = [line.rsplit("|", 2)[1].strip() for line in table.splitlines()[2:]]
    assert deltas and all(d in ("+0.000", "-") for d in deltas)
    assert (tmp_path / "comparison.md").read_text().strip() == table.strip()
    assert (tmp_path / "a" / "summary.json").exists() and list((tmp_path / "a").glob("*.png"))


def test_bad_arguments(tmp_path):
    with pytest.raises(UserError, match="pair up"):
        compare_policies.main(compare_policies.Args(checkpoints="x,y", labels="a", out=str(tmp_path)))
    with pytest.raises(UserError, match="no policy checkpoint"):
        compare_policies.main(compare_policies.Args(checkpoints=str(tmp_path), labels="a", out=str(tmp_path)))
