"""The experts' numpy runs on the same OpenBLAS kernels on every CPU (tools/blas_pin.py): pinned to
Haswell's unless the user chose, and every tool that runs an expert pins before numpy loads."""
import ast
import os
import subprocess
import sys

import pytest
from conftest import ROOT

import blas_pin

# every file that runs a scripted expert in its own process (resteer_loop calls collect_demos and steergen in-process)
EXPERT_TOOLS = ["tools/collect_demos.py", "tools/steergen.py", "tools/expert.py", "tools/scripted_demo.py",
                "tools/resteer_loop.py", "bench/expert_success.py"]
ASK = "import blas_pin, numpy, os; print(os.environ.get('OPENBLAS_CORETYPE'), blas_pin.corename())"


def run(env_core):
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    if env_core:
        env["OPENBLAS_CORETYPE"] = env_core
    env["PYTHONPATH"] = str(ROOT / "tools")
    out = subprocess.run([sys.executable, "-c", ASK], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.split(), out.stderr


def test_cpuinfo_flags(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx fma avx2 avx512f\n\nflags\t\t: fpu\n")
    assert blas_pin.cpu_has_avx2_fma(str(f))
    f.write_text("flags\t\t: fpu sse2 avx avx2\n")        # no fma
    assert not blas_pin.cpu_has_avx2_fma(str(f))
    assert not blas_pin.cpu_has_avx2_fma(str(tmp_path / "missing"))


@pytest.mark.skipif(not blas_pin.cpu_has_avx2_fma(), reason="CPU without AVX2/FMA: nothing is pinned")
def test_pins_haswell_unless_the_user_chose():
    (env, core), err = run("")
    assert env == "Haswell" and core == "Haswell" and err == ""
    (env, core), _ = run("Sandybridge")                   # the user's choice wins (AVX only: runs anywhere here)
    assert env == "Sandybridge" and core == "Sandybridge"


def test_expert_tools_pin_before_numpy():
    for name in EXPERT_TOOLS:
        tree = ast.parse((ROOT / name).read_text())
        imports = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))
                   and getattr(n, "module", None) != "__future__"]
        first = imports[0]
        assert isinstance(first, ast.Import) and first.names[0].name == "blas_pin", name
