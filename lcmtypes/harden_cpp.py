"""Make lcm-gen's C++ decoders safe for any bytes (run by the Makefile after lcm-gen -x).

    python3 lcmtypes/harden_cpp.py build/lcmgen/cpp/resteer

LCM 1.5.3's generated `_decodeNoHash` resizes vectors to lengths read from the message before any
check, and its string reads accept lengths <= 0 (docs/messages.md, "Decoding any bytes"). This
rewrites every generated header in place:
  - `this->X.resize(N);`  ->  `if (!::lcm_safe::fits(this->X, N, maxlen - pos)) return -1;` first;
  - `if(L > maxlen - pos) return -1;` (a string length)  ->  `if(L < 1 || L > maxlen - pos) ...`;
and then checks that no decoder construct is left unguarded: every array decode whose count is read
from the message follows a guarded resize, every string read follows a patched check. A construct it
does not recognise (a new lcm-gen, a new kind of field) fails the build with the line named, so
every type, present and future, is covered or the build stops. It also writes all_types.h, an
X-macro list of every type, for the decoder check (tests/decode_check.cc).
"""
import re
import shutil
import sys
from pathlib import Path

GUARD = "::lcm_safe::fits("
RESIZE = re.compile(r"^(\s*)this->(\S+?)\.resize\(([^;]+)\);\s*$")
STRLEN = re.compile(r"^(\s*)if\((\w+) > maxlen - pos\) return -1;\s*$")
DECODE_ARRAY = re.compile(r"__\w+_decode_array\(\s*buf, offset \+ pos, maxlen - pos, &this->(\S+?)\[0\], (.+?)\);")
STR_ASSIGN = re.compile(r"\.assign\(\s*static_cast<const char\*>\(buf\)")


def harden(text: str, name: str) -> str:
    out, lines = [], text.split("\n")
    in_decode = False
    for no, line in enumerate(lines, 1):
        if re.match(r"^int \w+::_decodeNoHash\(", line):
            in_decode = True
        elif in_decode and line == "}":
            in_decode = False
        if not in_decode:
            out.append(line)
            if line.startswith("#include <lcm/lcm_coretypes.h>"):
                out.append('#include "lcm_safe.hpp"')
            continue
        m = RESIZE.match(line)
        if m:
            ind, field, n = m.groups()
            out.append(f"{ind}if (!{GUARD}this->{field}, {n}, maxlen - pos)) return -1;")
            out.append(line)
            continue
        m = STRLEN.match(line)
        if m:
            ind, var = m.groups()
            out.append(f"{ind}if({var} < 1 || {var} > maxlen - pos) return -1;")
            continue
        out.append(line)
    return "\n".join(out)


def check(text: str, name: str) -> list[str]:
    """Unguarded constructs left in the decoders of one header (empty = safe)."""
    problems, lines = [], text.split("\n")
    in_decode = False
    for i, line in enumerate(lines):
        if re.match(r"^int \w+::_decodeNoHash\(", line):
            in_decode = True
        elif in_decode and line == "}":
            in_decode = False
        if not in_decode:
            continue
        where = f"{name}:{i + 1}: {line.strip()}"
        if ".resize(" in line and GUARD not in lines[i - 1]:
            problems.append("unguarded resize: " + where)
        m = DECODE_ARRAY.search(line)
        if m and not m.group(2).strip().isdigit():
            prev = lines[i - 1]
            if f"this->{m.group(1)}.resize(" not in prev:
                problems.append("array decode with a message-given count and no guarded resize: " + where)
        elif "_decode_array(" in line and "&this->" in line and "[0]" in line and not m:
            problems.append("unrecognised array decode: " + where)
        if STR_ASSIGN.search(line):
            back = "\n".join(lines[max(0, i - 3):i])
            if "< 1 ||" not in back:
                problems.append("string read without a length check: " + where)
        if re.search(r"\bnew\b|malloc\(|memcpy\(", line):
            problems.append("allocation or copy the checker does not know: " + where)
    return problems


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.split("\n")[2].strip(), file=sys.stderr)
        return 2
    d = Path(argv[1])
    headers = sorted(p for p in d.glob("*_t.hpp"))
    if not headers:
        print(f"error: no generated headers in {d}", file=sys.stderr)
        return 1
    problems = []
    for h in headers:
        text = h.read_text()
        if GUARD not in text:  # idempotent: a re-run leaves hardened headers alone
            text = harden(text, h.name)
            h.write_text(text)
        problems += check(text, h.name)
    if problems:
        for p in problems:
            print(f"error: {p}", file=sys.stderr)
        return 1
    shutil.copy(Path(__file__).with_name("lcm_safe.hpp"), d / "lcm_safe.hpp")
    types = [h.stem for h in headers]
    (d / "all_types.h").write_text(
        "// every generated type (lcmtypes/harden_cpp.py): RESTEER_LCM_TYPE(name) once each\n"
        + "".join(f'#include "{t}.hpp"\n' for t in types)
        + "#define RESTEER_LCM_TYPES(X) " + " ".join(f"X({t})" for t in types) + "\n")
    print(f"hardened {len(headers)} generated decoders in {d}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
