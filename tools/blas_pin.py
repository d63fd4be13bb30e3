"""Pin numpy's OpenBLAS to its AVX2 (Haswell) kernels, so scripted demos are the same bytes on every CPU.

    .venv/bin/python -c 'import blas_pin, numpy; print(blas_pin.corename())'    # Haswell
    OPENBLAS_CORETYPE=SkylakeX .venv/bin/python tools/collect_demos.py ...      # your choice wins

numpy's OpenBLAS picks its kernels by CPU when numpy loads. The scripted experts' small matrix
products and norms (tools/waypoints.py) then round differently in the last bit on a CPU whose
kernels are AVX-512 ones (SkylakeX and its successors): episodes drift, and data/SHA256SUMS is
not re-made byte for byte (the same 50 drawer demos: 5089e7d0... with the AVX2 kernels,
575b13bb... with SkylakeX's). Importing this module before numpy sets OPENBLAS_CORETYPE=Haswell
unless it is set already; Haswell kernels need AVX2 and FMA (x86-64 CPUs from 2013 on), so on a
CPU without them, or not x86-64, nothing is pinned. The files that run an expert in their own
process (collect_demos, steergen, expert, scripted_demo, resteer_loop, bench/expert_success)
import it first; child processes inherit the variable.
"""
from __future__ import annotations

import ctypes
import glob
import os
import platform
import sys

CORE = "Haswell"


def cpu_has_avx2_fma(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """True when the first CPU's flags list avx2 and fma (False when unreadable)."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return {"avx2", "fma"} <= flags
    except OSError:
        pass
    return False


def pin() -> str | None:
    """Set OPENBLAS_CORETYPE (unless set) before numpy loads; the value in force, or None."""
    if "OPENBLAS_CORETYPE" not in os.environ and platform.machine() in ("x86_64", "AMD64") \
            and cpu_has_avx2_fma():
        if "numpy" in sys.modules:   # too late for this process; its children still get it
            print("blas_pin: numpy was imported first; this process keeps its CPU's OpenBLAS kernels",
                  file=sys.stderr)
        os.environ["OPENBLAS_CORETYPE"] = CORE
    return os.environ.get("OPENBLAS_CORETYPE")


def corename() -> str:
    """The kernel family numpy's bundled OpenBLAS uses in this process ("" without a bundled one)."""
    import numpy
    for path in glob.glob(os.path.join(os.path.dirname(numpy.__file__), os.pardir, "numpy.libs", "*openblas*.so*")):
        fn = ctypes.CDLL(path).scipy_openblas_get_corename64_
        fn.restype = ctypes.c_char_p
        return fn().decode()
    return ""

pin()
