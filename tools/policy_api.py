"""Bring your own policy: the Python policy API of tools/serve_policy.py --policy (docs/own_policy.md).

    .venv/bin/python tools/serve_policy.py --policy policy/examples/toy_policy.py:ToyPolicy &
    .venv/bin/python tools/serve_policy.py --policy my_pkg.my_module:MyPolicy --policy-kwargs '{"ckpt": "/x"}' &

A policy is any object with openpi's BasePolicy shape (an openpi policy object works unchanged):

    class MyPolicy:
        def __init__(self, **kwargs): ...            # keyword arguments of --policy-kwargs (a JSON object)
        def infer(self, obs: dict) -> dict: ...       # {"actions": (H, D) array}, H >= 1, values in [-1, 1]
        def sample(self, obs: dict, n: int, seed: int) -> np.ndarray: ...   # optional: (n, H, D), for CMI
        def reset(self) -> None: ...                  # optional: called when a new episode starts

obs holds the keys of the openpi serve map (--openpi-map, default LIBERO; openpi_backend.build_request):
"observation/state" (float32 (8,): eef_pos 3, eef axis-angle 3, gripper finger positions 2), "prompt"
(the instruction in force), and, when the sim publishes the cameras, "observation/image" and
"observation/wrist_image" (uint8 224 x 224 x 3, flipped and padded as for openpi's LIBERO policies).

load_policy_class("module:Class" or "path/to/file.py:Class", kwargs) imports the class and returns an
instance; every problem (bad spec, import error, no infer, a failing constructor) is one PolicyError line.
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import os
import re
import sys
import traceback
from typing import Any, Protocol, runtime_checkable

import numpy as np

from cli import UserError


@runtime_checkable
class Policy(Protocol):
    """What serve_policy --policy needs: infer. sample and reset are optional (checked with hasattr)."""

    def infer(self, obs: dict) -> dict:
        """{"actions": (H, D)} for one observation dict (the keys above); other reply keys are ignored."""
        ...


class SamplingPolicy(Policy, Protocol):
    def sample(self, obs: dict, n: int, seed: int) -> Any:
        """(n, H, D): n chunks at obs (its "prompt" set to the instruction asked about), a function of
        (obs, n, seed) only; the CMI scorer asks every instruction of one request with the same seed."""
        ...


class PolicyError(UserError):
    """A policy that cannot be loaded or used: one `error:` line at start-up."""


_MODULES: dict = {}   # target -> imported module (a file is executed once)


def parse_spec(spec: str) -> tuple[str, str]:
    """("module.name" or "path/file.py", "Class") of a --policy value (PolicyError if malformed)."""
    target, _, cls = (spec or "").rpartition(":")
    if not target.strip() or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*", cls):
        raise PolicyError(f"--policy {spec!r}: want module:Class or path/to/file.py:Class")
    if not target.endswith(".py") and not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*", target):
        raise PolicyError(f"--policy {spec!r}: {target!r} is neither a module name nor a .py file")
    return target, cls


def _import(spec: str):
    target, _ = parse_spec(spec)
    if target not in _MODULES:
        _MODULES[target] = _import_target(spec, target)
    return _MODULES[target]


def _import_target(spec: str, target: str):
    if target.endswith(".py"):
        path = os.path.abspath(target)
        if not os.path.isfile(path):
            raise PolicyError(f"--policy {spec!r}: no file {target}")
        name = "resteer_user_policy_" + re.sub(r"\W", "_", os.path.splitext(os.path.basename(path))[0])
        if os.path.dirname(path) not in sys.path:   # its sibling modules import as they would next to it
            sys.path.append(os.path.dirname(path))
        loader_spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(loader_spec)
        sys.modules[name] = mod   # before exec: dataclasses, pickling and typing look it up
        try:
            loader_spec.loader.exec_module(mod)
        except BaseException as e:
            sys.modules.pop(name, None)
            raise PolicyError(f"--policy {spec!r}: cannot import {target}: {_last(e)}") from None
        return mod
    if os.getcwd() not in sys.path:   # a module next to where the tool is run
        sys.path.append(os.getcwd())
    try:
        return importlib.import_module(target)
    except BaseException as e:   # ImportError, SyntaxError, whatever the module raises (even SystemExit)
        raise PolicyError(f"--policy {spec!r}: cannot import {target}: {_last(e)}") from None


def _last(e: BaseException) -> str:
    """The exception and where in the user's code it happened, on one line."""
    tb = traceback.extract_tb(e.__traceback__)
    where = next((f" ({os.path.basename(f.filename)}:{f.lineno})" for f in reversed(tb)
                  if "importlib" not in f.filename and f.filename != __file__ and "<frozen" not in f.filename), "")
    return f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}{where}"


def source_file(spec: str) -> str:
    """The source file of the spec's module ("" if it has none, e.g. a built-in or namespace package)."""
    mod = _import(spec)
    f = getattr(mod, "__file__", None) or ""
    return os.path.abspath(f) if f and f.endswith(".py") and os.path.isfile(f) else ""


def source_sha256(spec: str) -> str:
    """sha256 of the spec's module source file: a changed policy file is a different policy ("" if none)."""
    f = source_file(spec)
    if not f:
        return ""
    with open(f, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


def parse_kwargs(text: str) -> dict:
    """--policy-kwargs: a JSON object ("" = {})."""
    if not text:
        return {}
    try:
        kw = json.loads(text)
    except ValueError as e:
        raise PolicyError(f"--policy-kwargs: not JSON: {e}") from None
    if not isinstance(kw, dict):
        raise PolicyError(f"--policy-kwargs: want a JSON object of keyword arguments, got {type(kw).__name__}")
    return kw


def load_policy_class(spec: str, kwargs: dict | None = None):
    """An instance of the class named by spec ("module:Class" or "path/to/file.py:Class"), constructed
    with **kwargs; PolicyError (one line) on a bad spec, an import error, no such class, no infer method,
    or a constructor that fails."""
    _, cls_name = parse_spec(spec)
    mod = _import(spec)
    obj = mod
    for part in cls_name.split("."):
        if not hasattr(obj, part):
            raise PolicyError(f"--policy {spec!r}: {getattr(mod, '__file__', None) or mod.__name__} has no {cls_name}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise PolicyError(f"--policy {spec!r}: {cls_name} is not a class")
    try:
        pol = obj(**(kwargs or {}))
    except Exception as e:
        raise PolicyError(f"--policy {spec!r}: {cls_name}(**{json.dumps(kwargs or {})}) failed: {_last(e)}") from None
    if not callable(getattr(pol, "infer", None)):
        raise PolicyError(f"--policy {spec!r}: {cls_name} has no infer(obs) method (want openpi's BasePolicy "
                          "shape: infer(obs) -> {'actions': (H, D)})")
    return pol


def check_samples(a, n: int, dim: int) -> np.ndarray:
    """sample()'s result as float32 (n, H, dim), finite, in [-1, 1] (within 1e-3, then clipped); ValueError."""
    try:
        x = np.asarray(a)
    except Exception as e:
        raise ValueError(f"sample() returned {type(a).__name__}, not an array: {e}") from None
    if x.dtype.kind not in "fiu":
        raise ValueError(f"sample() returned dtype {x.dtype}, want numbers")
    if x.ndim != 3 or x.shape[0] != n or x.shape[1] < 1 or x.shape[2] != dim:
        raise ValueError(f"sample() returned shape {x.shape}, want ({n}, horizon, {dim})")
    x = x.astype(np.float64)
    if not np.isfinite(x).all():
        raise ValueError("sample() returned non-finite actions")
    if np.abs(x).max() > 1 + 1e-3:
        raise ValueError(f"sample() returned actions outside [-1, 1] (max |a| = {np.abs(x).max():.4g})")
    return np.clip(x, -1, 1).astype(np.float32)
