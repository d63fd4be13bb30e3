"""Every tool's --help: exits 0 quickly and shows the module docstring's examples as written (a trailing
backslash continuation survives: the docstrings with one are raw) and every option's default."""
import ast
import re
import subprocess
import sys

import pytest
from conftest import ROOT

TOOLS = sorted(p for p in (ROOT / "tools").glob("*.py")
               if re.search(r'^if __name__ == "__main__":', p.read_text(), re.M))


def first_example(path) -> str:
    """The docstring's first shell example line (indented, a command), as the source spells it."""
    tree = ast.parse(path.read_text())
    node = tree.body[0].value
    src = path.read_text().splitlines()[node.lineno - 1:node.end_lineno]
    doc = ast.get_docstring(tree, clean=False) or ""
    for line in src:
        m = re.match(r"\s{2,}((?:\.venv/bin/python|build/|tools/|bench/|make |python|unshare|sh )\S*.*)$", line)
        if m:
            text = m.group(1).rstrip()
            assert text.replace("\\\\", "\\") in doc or text in doc
            return text if src[0].lstrip().startswith(("r'", 'r"')) else text.replace("\\\\", "\\")
    return ""


def test_every_tool_has_an_example():
    assert len(TOOLS) >= 20
    assert [p.name for p in TOOLS if not first_example(p)] == []


@pytest.mark.parametrize("path", TOOLS, ids=lambda p: p.name)
def test_help_shows_the_first_example_verbatim(path):
    r = subprocess.run([sys.executable, str(path), "--help"], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    example = first_example(path)
    assert example in r.stdout, (example, r.stdout[:1500])
    if example.endswith("\\"):   # a continued example: the next line starts a new output line
        assert example + "\n" in r.stdout


def options_without_default(help_text: str) -> list:
    """--flags of the help's options section whose help names no default (nor says required)."""
    section = help_text.split("\noptions:\n", 1)[-1]
    entries = re.split(r"\n(?=  -)", section)
    return [e.split()[0] for e in entries if e.lstrip().startswith("--")
            and not re.search(r"default|required", " ".join(e.split()))]


@pytest.mark.parametrize("name", ["dataset.py", "log_to_dataset.py", "steer_scores.py", "inject.py", "expert.py"])
def test_help_names_every_options_default(name):
    r = subprocess.run([sys.executable, str(ROOT / "tools" / name), "--help"], capture_output=True, text=True,
                       timeout=30, cwd=ROOT)
    assert r.returncode == 0 and options_without_default(r.stdout) == [], r.stdout
