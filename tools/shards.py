"""Sharding a run's keys: `--shard I/N` keeps every N-th key of the run's canonical key list, from the I-th.

    import shards
    i, n = shards.parse("--shard", "1/4")          # (1, 4); "" -> None
    mine = shards.take(keys, "1/4")                # keys[1::4]: round-robin, so every shard gets every kind of key
    full = shards.interleave([keys[0::4], keys[1::4], keys[2::4], keys[3::4]])   # == keys

The partition depends only on the run's key list (its grid, --cells file or plan), never on the host,
the time or which shard ran first, so a shard re-run with the same command resumes its own keys and N
shards together hold each key exactly once. keys_sha256() names a key list in shard records, so a
merge can refuse shards of different runs; check_complete(name, specs) -> N checks that a merge was given
each of the N shards of one run exactly once; describe(spec) names a shard in messages.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cli

from cli import UserError

MAX_SHARDS = 10000


def parse(name: str, spec: str) -> tuple[int, int] | None:
    """(index, count) of an "I/N" spec (0 <= I < N), None for ""; UserError naming the flag otherwise."""
    if not spec:
        return None
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError:
        raise UserError(f"{name} {spec!r}: want I/N, e.g. 0/4 (shard I of N, counting from 0)") from None
    if not 1 <= n <= MAX_SHARDS or not 0 <= i < n:
        raise UserError(f"{name} {spec!r}: want 0 <= I < N <= {MAX_SHARDS}")
    return i, n


def take(keys: list, spec: str) -> list:
    """The keys of shard spec ("" = all of them)."""
    p = parse("--shard", spec)
    return list(keys) if p is None else list(keys[p[0]::p[1]])


def interleave(parts: list[list]) -> list:
    """The full key list from its N shards' lists, in shard order (the inverse of take)."""
    n = len(parts)
    total = sum(len(p) for p in parts)
    out = []
    for pos in range(total):
        part = parts[pos % n]
        if pos // n >= len(part):
            raise ValueError("shard key lists do not interleave (sizes differ by more than one)")
        out.append(part[pos // n])
    return out


def keys_sha256(keys: list) -> str:
    """A digest of a key list (tuples as JSON lists): equal only for the same keys in the same order."""
    return hashlib.sha256(json.dumps([list(k) if isinstance(k, tuple) else k for k in keys]).encode()).hexdigest()


def describe(spec: str) -> str:
    """"--shard I/N", or "no --shard" for "" (for messages such as "DIR was made with --shard 0/2")."""
    return f"--shard {spec}" if spec else "no --shard"


def check_complete(name: str, specs: list[str]) -> int:
    """N, if specs (in any order) are the N shards 0/N .. N-1/N of one run, each once; UserError naming name
    (the merging flag) otherwise."""
    parsed = [parse(name, s) for s in specs]
    if not parsed or None in parsed:
        raise UserError(f"{name}: want the output directories of --shard runs (one was not sharded)")
    counts = {n for _, n in parsed}
    if len(counts) != 1:
        raise UserError(f"{name}: shards of different counts ({', '.join(sorted(set(specs)))})")
    n = counts.pop()
    have = sorted(i for i, _ in parsed)
    if have != list(range(n)):
        missing = ", ".join(f"{i}/{n}" for i in sorted(set(range(n)) - set(have)))
        twice = ", ".join(f"{i}/{n}" for i in sorted({i for i in have if have.count(i) > 1}))
        raise UserError(f"{name}: want each of the {n} shards once" + (f"; missing {missing}" if missing else "")
                        + (f"; given twice {twice}" if twice else ""))
    return n


def check_flags(shard: str, merge_shards: str) -> None:
    """Parse-time checks of a collection's --shard and --merge-shards (DIR,DIR,...: each a shard's --out)."""
    parse("--shard", shard)
    if merge_shards:
        if shard:
            raise UserError("--merge-shards joins shards into an unsharded --out; drop --shard")
        for d in merge_shards.split(","):
            cli.in_file("--merge-shards", str(Path(d) / "manifest.json"))
