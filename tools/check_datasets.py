"""Check a checkpoint's training datasets against the sha256 its config.json recorded for each
(info.datasets: path, sha256): is each one present here, and do its bytes still hash to it?

    .venv/bin/python tools/check_datasets.py ckpt/steergen/policy
    .venv/bin/python tools/check_datasets.py ckpt/steergen --root /elsewhere/checkout   # paths relative to it
    make data      # re-makes the bundled checkpoints' training datasets, then runs this check

stdout: one tab-separated line per dataset: path, recorded sha256, present (yes/no), matches
(yes/no, `-` if absent). Exit 0 when every dataset is present and matches; otherwise one `error:`
line on stderr naming the missing and the different ones, exit 1. The recorded paths are relative
to --root (default: the current directory, the repository root for the bundled checkpoints).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import cli
from cli import UserError


@dataclass
class Args:
    checkpoint: str = field(default="", metadata={"nargs": "?"})  # policy checkpoint (or a train_bc.py run dir)
    root: str = ""   # directory the recorded dataset paths are relative to ("" = the current directory)

    def check(self) -> None:
        if not self.checkpoint:
            raise UserError("give a checkpoint, e.g. ckpt/steergen/policy")
        cli.checkpoint("checkpoint", self.checkpoint)
        if self.root:
            cli.in_dir("--root", self.root)


@dataclass
class Row:
    path: str                 # the dataset path as recorded
    sha256: str               # the recorded sha256
    present: bool             # a file at root/path
    matches: bool | None      # its sha256 equals the recorded one (None: not present)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def recorded(ckpt: str) -> list[dict]:
    """info.datasets of the checkpoint's config.json: [{"path", "sha256", ...}]; refuses a malformed one."""
    cfg = Path(cli.checkpoint("checkpoint", ckpt)) / "config.json"
    try:
        info = json.loads(cfg.read_text()).get("info", {})
    except (OSError, ValueError, AttributeError) as e:
        raise UserError(f"{cfg}: {e}") from None
    ds = info.get("datasets") if isinstance(info, dict) else None
    if not isinstance(ds, list) or not ds:
        raise UserError(f"{cfg}: records no training datasets (info.datasets)")
    for k, d in enumerate(ds):
        if not (isinstance(d, dict) and isinstance(d.get("path"), str) and isinstance(d.get("sha256"), str)):
            raise UserError(f"{cfg}: info.datasets[{k}]: want {{\"path\": ..., \"sha256\": ...}}, got {json.dumps(d)}")
    return ds


def check(ckpt: str, root: str = "") -> list[Row]:
    """One Row per recorded training dataset of the checkpoint."""
    rows = []
    for d in recorded(ckpt):
        p = Path(root or ".") / d["path"]
        present = p.is_file()
        rows.append(Row(d["path"], d["sha256"], present, file_sha256(p) == d["sha256"].lower() if present else None))
    return rows


def main(args: Args) -> int:
    rows = check(args.checkpoint, args.root)
    for r in rows:
        matches = "-" if r.matches is None else "yes" if r.matches else "no"
        print(f"{r.path}\t{r.sha256}\t{'yes' if r.present else 'no'}\t{matches}", flush=True)
    missing = [r.path for r in rows if not r.present]
    different = [r.path for r in rows if r.matches is False]
    why = ([f"missing: {', '.join(missing)}"] if missing else []) + \
        ([f"sha256 differs from the recorded one: {', '.join(different)}"] if different else [])
    if why:
        raise UserError(f"{args.checkpoint}: of its {len(rows)} training datasets, " + "; ".join(why))
    return 0


if __name__ == "__main__":
    cli.run(main, Args, __doc__)
