"""Command lines from argument dataclasses: one flag per field, help from its comment
(a field with metadata {"nargs": ...} is a positional argument instead).

    from cli import run
    run(main, Args, __doc__)      # under `if __name__ == "__main__":`

Bad command lines fail at parse time with one `error: ...` line on stderr: argparse's own
errors exit 2 (ArgParser), and an Args class with a `check(self)` method has it called right
after parsing, a UserError from it exiting 1. main(args) itself never re-parses, so tests can
call it directly. The helpers below (positive, task_list, slice_steps, out_dir, checkpoint, ...)
raise UserError naming the flag.
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import math
import os
import re
import sys
import tempfile
from pathlib import Path


class UserError(Exception):
    """A problem with the user's input: printed as one `error: ...` line, exit 1."""


def fail(msg, code: int = 1):
    """Print one `error: msg` line (newlines folded) on stderr and exit with code."""
    print("error: " + " ".join(str(msg).split("\n")), file=sys.stderr)
    sys.exit(code)


class ArgParser(argparse.ArgumentParser):
    """argparse whose errors are one `error: ...` line on stderr (no usage block), exit 2."""

    def error(self, message):
        fail(message, 2)


def check_args(args):
    """Call args.check() if its class has one; a UserError becomes one error line, exit 1."""
    check = getattr(args, "check", None)
    if callable(check):
        try:
            check()
        except UserError as e:
            fail(e, 1)
    return args


def _comments(cls) -> dict:
    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    return {m.group(1): m.group(2).strip() for m in re.finditer(r"^\s+(\w+)\s*:.*?#\s*(.*)$", src, re.M)}


def parse(cls, doc: str, argv=None):
    p = ArgParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    help_of = _comments(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        dflt = f.default_factory() if f.default is dataclasses.MISSING else f.default   # default_factory=list
        h = help_of.get(f.name, "") + f" (default: {dflt!r})"
        if "nargs" in f.metadata:  # a positional argument: field(default=..., metadata={"nargs": "?" or "+"})
            p.add_argument(f.name, nargs=f.metadata["nargs"], default=dflt, help=h)
            continue
        if isinstance(f.default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=h)
        else:
            p.add_argument(flag, type=type(f.default), default=f.default, help=h)
    return check_args(cls(**vars(p.parse_args(argv))))


def run(main, cls, doc: str) -> None:
    """Parse, call main(args), exit with its code; user errors and ^C as one line."""
    args = parse(cls, doc)
    try:
        rc = main(args)  # an int is the exit code; anything else (e.g. a result dict) means 0
        sys.exit(rc if isinstance(rc, int) else 0)
    except UserError as e:
        fail(e, 1)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        sys.exit(130)


class Progress:
    """Progress lines on stderr: on a terminal each line overwrites the last (\\r); otherwise (a
    log file, a pipe) a full newline-terminated line at most every `every_s` seconds, and the
    last one at done(). progress(line) is called as often as one likes.

        prog = cli.Progress()
        for ...: prog(f"evaluate: {n}/{total} rollouts")
        prog.done()
    """

    def __init__(self, every_s: float = 5.0, stream=None):
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s, self.last_t, self.line, self.printed = every_s, -math.inf, "", ""

    def __call__(self, line: str, force: bool = False) -> None:
        import time
        self.line = line
        if self.tty:
            self.stream.write("\r" + line + "\x1b[K")
            self.stream.flush()
            self.printed = line
        elif force or time.monotonic() - self.last_t >= self.every_s:
            self.last_t = time.monotonic()
            self.stream.write(line + "\n")
            self.stream.flush()
            self.printed = line

    def done(self) -> None:
        """End the progress output: the last line in full (if not printed already), a newline on a tty."""
        if self.tty:
            if self.printed:
                self.stream.write("\n")
                self.stream.flush()
        elif self.line and self.line != self.printed:
            self(self.line, force=True)
        self.printed = ""


# ---------------------------------------------------------------------------- checks for Args.check()
N_TASKS = {"libero_goal": 10, "droid_kitchen": 4}   # tasks per scene (sim/libero_goal.h, sim/droid_kitchen.h)
MAX_TASKS = max(N_TASKS.values())   # task indices are checked against this before a sim says its count


def _number(name: str, v):
    if not isinstance(v, (int, float)) or (isinstance(v, float) and not math.isfinite(v)):
        raise UserError(f"{name} must be a finite number, got {v}")
    return v


def positive(name: str, v):
    """v > 0 (a count, a duration)."""
    if not _number(name, v) > 0:
        raise UserError(f"{name} must be > 0, got {v}")
    return v


def nonneg(name: str, v):
    """v >= 0."""
    if not _number(name, v) >= 0:
        raise UserError(f"{name} must be >= 0, got {v}")
    return v


def in_range(name: str, v, lo, hi):
    """lo <= v <= hi."""
    if not lo <= _number(name, v) <= hi:
        raise UserError(f"{name} must be in [{lo}, {hi}], got {v}")
    return v


int_range = in_range


def choice(name: str, v, options):
    """v is one of options."""
    if v not in options:
        raise UserError(f"{name} {v!r}: want one of {', '.join(map(str, options))}")
    return v


def task_list(name: str, s: str, n_tasks: int = MAX_TASKS, where: str = "") -> list[int]:
    """Task indices of a comma list, or "all" (every one of n_tasks): distinct ints in [0, n_tasks).
    At parse time n_tasks is MAX_TASKS; check again with the sim's count once it is known."""
    if s.strip() == "all":
        return list(range(n_tasks))
    out: list[int] = []
    for x in s.split(","):
        try:
            t = int(x)
        except ValueError:
            raise UserError(f"{name} {s!r}: {x.strip()!r} is not a task index (want a comma list of "
                            "integers, or all)") from None
        if not 0 <= t < n_tasks:
            raise UserError(f"{name} {s}: no task {t} ({where or 'scenes have at most'} {n_tasks} tasks, "
                            f"0-{n_tasks - 1})")
        if t in out:
            raise UserError(f"{name} {s}: task {t} given twice")
        out.append(t)
    return out


def slice_steps(name: str, s: str, below: int | None = None) -> list[int]:
    """The steps of 'start:stop:stride' ('start:stop': stride 1): start >= 0, stride > 0, not
    empty, and each step < below if given."""
    parts = s.split(":")
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        a, b, c = (int(x) for x in parts + ["1"] * (3 - len(parts)))
    except ValueError:
        raise UserError(f"{name} {s!r}: want start:stop:stride (integers)") from None
    if a < 0 or c <= 0:
        raise UserError(f"{name} {s}: want start >= 0 and stride > 0")
    steps = list(range(a, b, c))
    if not steps:
        raise UserError(f"{name} {s}: no steps (stop must be > start)")
    if below is not None and steps[-1] >= below:
        raise UserError(f"{name} {s}: step {steps[-1]} is not below {below}")
    return steps


def out_dir(name: str, path: str) -> str:
    """A directory we can write: it exists and is writable, or its nearest existing parent is a
    writable directory (probed with a temporary directory; nothing is left behind)."""
    if not path:
        raise UserError(f"{name}: a directory is required")
    base = Path(path)
    while not base.exists() and base.parent != base:
        base = base.parent
    if not base.is_dir():
        raise UserError(f"{name} {path}: {base} is not a directory")
    try:
        os.rmdir(tempfile.mkdtemp(dir=base, prefix=".cli-check-"))
    except OSError as e:
        raise UserError(f"{name} {path}: cannot write there ({base}: {e.strerror})") from None
    return path


def out_file(name: str, path: str) -> str:
    """A file we can write: not a directory, in a directory out_dir accepts."""
    if not path:
        raise UserError(f"{name}: a file name is required")
    if Path(path).is_dir():
        raise UserError(f"{name} {path}: is a directory")
    out_dir(name, str(Path(path).parent))
    return path


def in_file(name: str, path: str) -> str:
    """An existing readable file."""
    p = Path(path)
    if not p.exists():
        raise UserError(f"{name} {path}: no such file")
    if not p.is_file():
        raise UserError(f"{name} {path}: not a file")
    if not os.access(p, os.R_OK):
        raise UserError(f"{name} {path}: not readable")
    return path


def in_dir(name: str, path: str) -> str:
    """An existing directory."""
    if not Path(path).is_dir():
        raise UserError(f"{name} {path}: no such directory")
    return path


def in_path(name: str, path: str) -> str:
    """An existing file or directory."""
    if not Path(path).exists():
        raise UserError(f"{name} {path}: no such file or directory")
    return path


def checkpoint(name: str, path: str) -> str:
    """The policy checkpoint directory meant by path: path itself if it holds config.json, else
    path/policy (a tools/train_bc.py --out run directory, e.g. ckpt/base)."""
    p = Path(path)
    if (p / "config.json").is_file():
        return str(p)
    if (p / "policy" / "config.json").is_file():
        return str(p / "policy")
    raise UserError(f"{name} {path}: no policy checkpoint (neither {p / 'config.json'} nor "
                    f"{p / 'policy' / 'config.json'} exists)")


WEIGHTS_FILE = "weights.npz"   # policy/model.py WEIGHTS (not imported: that needs torch)


def weights_sha256(path: str, name: str = "--checkpoint") -> str:
    """The weights digest of the policy checkpoint meant by path (checkpoint()): sha256, as 64 lower-case
    hex digits, of its weights.npz file byte for byte. policy/model.py records the same digest in the
    checkpoint's config.json ("files") and checks it at load, so it names the weights a process loaded.
    The one definition of a checkpoint's identity (serve_policy.py publishes it in policy_info_t)."""
    import hashlib
    f = Path(checkpoint(name, path)) / WEIGHTS_FILE
    h = hashlib.sha256()
    try:
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError as e:
        raise UserError(f"{name} {path}: cannot read {f}: {e}") from None
    return h.hexdigest()


_COMMIT: dict = {}


def code_commit() -> str:
    """The git commit of this code (git rev-parse HEAD), + "-dirty" if tracked files have uncommitted
    changes (git status --porcelain, untracked files ignored); "" outside a git checkout or without git.
    Computed once per process."""
    if "c" not in _COMMIT:
        import subprocess
        root = Path(__file__).resolve().parent.parent
        try:
            head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                  timeout=10)
            c = head.stdout.strip() if head.returncode == 0 else ""
            if c:
                st = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                    capture_output=True, text=True, timeout=30)
                if st.returncode == 0 and st.stdout.strip():
                    c += "-dirty"
        except (OSError, subprocess.SubprocessError):
            c = ""
        _COMMIT["c"] = c
    return _COMMIT["c"]


def load_policy(path: str, name: str = "--checkpoint"):
    """policy.model.load of checkpoint(name, path); says which directory it loaded (one stderr line)."""
    d = checkpoint(name, path)
    from policy import model as pm
    try:
        pol = pm.load(d)
    except (OSError, ValueError) as e:
        raise UserError(f"{name} {path}: {e}") from None
    print(f"loaded checkpoint {d}" + (f" ({name} {path})" if d != path else ""), file=sys.stderr)
    return pol
