"""Atomic checkpoint files and RNG state capture.

A checkpoint is one `torch.save` file written to `<path>.tmp` and moved over `<path>` with `os.replace`, so a
crash mid-write leaves the previous checkpoint intact. Its content uses only tensors, numbers, strings, lists,
tuples and dicts, so it loads with `torch.load(weights_only=True)` (no arbitrary unpickling).
"""

from __future__ import annotations

import os
import random
from typing import Any

import numpy as np
import torch


def rng_state(generators: dict[str, torch.Generator] | None = None) -> dict[str, Any]:
    """torch (global CPU), numpy (legacy global) and python `random` states, plus any named torch generators."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": random.getstate(),
        "generators": {k: g.get_state() for k, g in (generators or {}).items()},
    }


def set_rng_state(state: dict[str, Any], generators: dict[str, torch.Generator] | None = None) -> None:
    """Inverse of `rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    for k, g in (generators or {}).items():
        g.set_state(state["generators"][k])


def save_atomic(obj: Any, path: str | os.PathLike) -> None:
    """torch.save to `path` via a temporary file in the same directory and os.replace."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


FILE = "checkpoint.pt"


def resolve(path: str | os.PathLike) -> str:
    """A checkpoint file from a file path or a run / shipped-checkpoint directory holding FILE. Raises
    FileNotFoundError naming what was looked for."""
    path = os.fspath(path)
    if os.path.isdir(path):
        inner = os.path.join(path, FILE)
        if not os.path.isfile(inner):
            raise FileNotFoundError(f"checkpoint not found: {path} is a directory without {FILE}")
        return inner
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    return path


def load(path: str | os.PathLike) -> dict[str, Any]:
    """A checkpoint (a file, or a directory holding FILE) as its dict of tensors."""
    return torch.load(resolve(path), map_location="cpu", weights_only=True)
