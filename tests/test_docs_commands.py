"""The commands in README.md and docs/*.md work on a fresh clone: every repository file they read
exists (or is made by an earlier command of the same block), and every tool they name answers
--help."""
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# results.md and performance.md are records of how each number was made, with the intermediate
# datasets of those runs (not bundled): their commands are checked for the tools they name only
RECORDS = {"results.md", "performance.md"}
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PATH = re.compile(r"(?<![\w/.-])((?:data|ckpt|docs|tools|bench|sim|tests|lcmtypes|policy)/[\w./*{},-]*[\w*}])")
# flags whose value is a file or directory the command writes
OUT_FLAGS = {"--out", "-f", "--record", "--from-switch", "--plot", "--write", "--out-dir", "--save", "-o"}
SHELL_WORDS = {"&", "&&", "|", ";", ">", "2>", ">>"}


def blocks(path: Path):
    """(line number, [command lines]) of every fenced code block, continuation lines joined."""
    text, out, cur, start, fenced = path.read_text().splitlines(), [], [], 0, False
    for n, line in enumerate(text, 1):
        if line.strip().startswith("```"):
            if fenced:
                out.append((start, cur))
            fenced, cur, start = not fenced, [], n
            continue
        if fenced:
            if cur and cur[-1].endswith("\\"):
                cur[-1] = cur[-1][:-1] + " " + line.strip()
            else:
                cur.append(line)
    return out


def commands():
    for doc in DOCS:
        for start, lines in blocks(doc):
            made: set[str] = set()
            for line in lines:
                code = line.split(" #")[0].strip()
                if not code or code.startswith(("#", "{", "[", "|", "<")):
                    continue
                yield doc, start, code, made


def words(code: str) -> list[str]:
    try:
        return shlex.split(code, comments=True)
    except ValueError:
        return code.split()


def read_paths(code: str, made: set) -> list[str]:
    """Repository paths a command reads (not those it writes); adds what it writes to `made`."""
    ws, reads = words(code), []
    for i, w in enumerate(ws):
        for p in (PATH.findall(part.split(":")[0]) for part in w.split(",")):
            p = p[0] if p else None
            if p is None:
                continue
            prev = ws[i - 1] if i else ""
            if prev in OUT_FLAGS or prev in (">", "2>", ">>") or w.startswith(("--out=", "--record=")):
                made.add(p.rstrip("/"))
            elif not any(p == m or p.startswith(m + "/") or p.startswith(m + ".") for m in made):
                reads.append(p)
    return reads


def exists(p: str) -> bool:
    if "{" in p:   # a brace list: every alternative
        head, rest = p.split("{", 1)
        alts, tail = rest.split("}", 1)
        return all(exists(head + a + tail) for a in alts.split(","))
    if "*" in p:
        return any(ROOT.glob(p))
    return (ROOT / p).exists() or (ROOT / p.rstrip(".")).exists()


def test_every_file_a_documented_command_reads_exists():
    missing = []
    for doc, start, code, made in commands():
        if doc.name in RECORDS:
            continue
        for p in read_paths(code, made):
            if not exists(p):
                missing.append(f"{doc.relative_to(ROOT)}:{start}: {p}   ({code[:90]})")
    assert not missing, "\n".join(missing)


def documented_tools() -> list[str]:
    tools = set()
    for doc, start, code, made in commands():
        for w in words(code):
            if re.fullmatch(r"tools/\w+\.py|bench/\w+\.py", w) or w == "build/resteer-sim":
                tools.add(w)
    return sorted(tools)


@pytest.mark.parametrize("tool", documented_tools())
def test_every_documented_tool_answers_help(tool):
    argv = [str(ROOT / tool)] if tool.startswith("build/") else [sys.executable, str(ROOT / tool)]
    r = subprocess.run([*argv, "--help"], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode == 0 and len(r.stdout + r.stderr) > 100, (tool, r.stderr[-500:])
