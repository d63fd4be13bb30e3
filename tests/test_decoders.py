"""Every generated C++ decoder is safe for any bytes: huge and negative lengths in every field of
every type (nested ones included), truncations, bit flips, garbage. No crash, no exception, bounded
memory, and valid messages still decode. Also: the hardening covers every type, and its checker
fails on an unhardened decoder (so a new type or a new lcm-gen cannot slip through)."""
import random
import subprocess
from pathlib import Path

import pytest
from hostile import mutations, record, sample, type_class, type_names

ROOT = Path(__file__).resolve().parent.parent
CHECK = ROOT / "build" / "decode-check"
HEADERS = ROOT / "build" / "lcmgen" / "cpp" / "resteer"
from lcmtypes import harden_cpp  # noqa: E402


def test_every_type_is_built_and_hardened():
    listed = subprocess.run([CHECK, "--list"], capture_output=True, text=True, check=True).stdout.split()
    assert listed == type_names()
    for name in type_names():
        text = (HEADERS / f"{name}.hpp").read_text()
        assert harden_cpp.check(text, name) == []
        assert text.count(".resize(") == text.count("::lcm_safe::fits(")


def test_checker_refuses_an_unhardened_decoder(tmp_path):
    lcm = tmp_path / "probe_t.lcm"
    lcm.write_text("package probe; struct probe_t { int64_t utime; int32_t n; double x[n]; string s;"
                   " string names[n]; int16_t m[n][2]; }")
    gen = ROOT / ".venv" / "bin" / "lcm-gen"
    subprocess.run([gen, "-x", "--cpp-hpath", tmp_path, lcm], check=True, capture_output=True)
    raw = (tmp_path / "probe" / "probe_t.hpp").read_text()
    problems = harden_cpp.check(raw, "probe_t.hpp")
    kinds = {p.split(":")[0] for p in problems}
    assert {"unguarded resize", "string read without a length check"} <= kinds
    assert harden_cpp.check(harden_cpp.harden(raw, "probe_t.hpp"), "probe_t.hpp") == []


def test_cpp_decoders_survive_hostile_bytes():
    rng = random.Random(0)
    records, valid = [], []
    names = type_names()
    for name in names:
        data = sample(type_class(name), rng).encode()
        valid.append(len(records))
        records.append(record(name, data))
        for bad in mutations(data, rng):
            records.append(record(name, bad))
            records.append(record(rng.choice(names), bad))  # a message of one type read as another
    assert len(records) > 5000
    r = subprocess.run([CHECK], input=b"".join(records), capture_output=True, timeout=120)
    assert r.returncode == 0, r.stderr.decode()[-500:]
    rcs = [tuple(map(int, line.split())) for line in r.stdout.decode().splitlines()]
    assert len(rcs) == len(records)
    for i in valid:  # untouched samples still decode, to their full length
        assert rcs[i][0] == len(records[i]) - len(names[valid.index(i)]) - 5
    refused = sum(1 for a, b in rcs if a < 0)
    assert refused > len(records) // 3
    growth_kb = int(r.stderr.decode().split("peak_rss_growth_kb")[1])
    assert growth_kb < 20 * 1024


@pytest.mark.parametrize("value", [0x10000000, 0x7FFFFFFF, -1])
def test_huge_length_in_nested_state_is_refused(value):
    """The reported crash: a length near 2^28 on an int64/double array inside observation_t."""
    import struct
    rng = random.Random(1)
    o = sample(type_class("observation_t"), rng)
    data = bytearray(o.encode())
    st = o.state.encode()[8:]  # the nested physics_state_t is encoded last, without fingerprint
    at = len(data) - len(st) + 8 + 8  # its utime, time_s, then nq
    assert struct.unpack_from(">i", data, at)[0] == o.state.nq
    struct.pack_into(">i", data, at, value)
    r = subprocess.run([CHECK], input=record("observation_t", bytes(data)), capture_output=True, timeout=30)
    assert r.returncode == 0 and r.stdout.split() == [b"-1", b"-1"]
