"""Command lines from argument dataclasses: one flag per field, help from its comment
(a field with metadata {"nargs": ...} is a positional argument instead).

    from cli import run
    run(main, Args, __doc__)      # under `if __name__ == "__main__":`
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import sys


class UserError(Exception):
    """A problem with the user's input: printed as one `error: ...` line, exit 1."""


def _comments(cls) -> dict:
    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    return {m.group(1): m.group(2).strip() for m in re.finditer(r"^\s+(\w+)\s*:.*?#\s*(.*)$", src, re.M)}


def parse(cls, doc: str, argv=None):
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    help_of = _comments(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        h = help_of.get(f.name, "") + f" (default: {f.default!r})"
        if "nargs" in f.metadata:  # a positional argument: field(default=..., metadata={"nargs": "?"})
            p.add_argument(f.name, nargs=f.metadata["nargs"], default=f.default, help=h)
            continue
        if isinstance(f.default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=h)
        else:
            p.add_argument(flag, type=type(f.default), default=f.default, help=h)
    return cls(**vars(p.parse_args(argv)))


def run(main, cls, doc: str) -> None:
    """Parse, call main(args), exit with its code; user errors and ^C as one line."""
    args = parse(cls, doc)
    try:
        rc = main(args)  # an int is the exit code; anything else (e.g. a result dict) means 0
        sys.exit(rc if isinstance(rc, int) else 0)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        sys.exit(130)
