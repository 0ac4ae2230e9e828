"""Checkpoints: atomic save, validated load.

A checkpoint is one ``torch.save`` file holding a dict::

    {"format": "grt-checkpoint", "version": 1,
     "model": state_dict (unwrapped: no "module." / "_orig_mod." prefixes),
     "model_config": GaussianRadarTransformer.config() kwargs,
     "optimizer": ..., "scheduler": ..., "scaler": ... or None,
     "epoch": completed epochs, "step_in_epoch": batches done in the current epoch,
     "global_step": int, "train_config": dict of the training options,
     "normalizer": FeatureNormalizer.state_dict() or None,
     "class_names": [...], "features": [...],
     "best_miou": float, "metrics": last validation metrics or None}

Writes go to a temporary file in the same directory followed by
``os.replace``, so a crash or Ctrl-C never leaves a truncated checkpoint under
the final name.  :func:`load_checkpoint` raises :class:`CheckpointError` with a
one-line reason for a missing, truncated/corrupt or foreign file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, Iterable, Mapping, Optional

import torch

__all__ = [
    "CheckpointError",
    "FORMAT",
    "VERSION",
    "unwrap_model",
    "clean_state_dict",
    "save_checkpoint",
    "load_checkpoint",
    "check_config_matches",
]

FORMAT = "grt-checkpoint"
VERSION = 1
REQUIRED_KEYS = ("model", "model_config", "epoch", "class_names")
_PREFIXES = ("module.", "_orig_mod.")


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, corrupt, or does not fit the request."""


def unwrap_model(model: torch.nn.Module) -> torch.nn.Module:
    """Strip DDP (``.module``) and ``torch.compile`` (``._orig_mod``) wrappers."""
    while True:
        if isinstance(model, torch.nn.parallel.DistributedDataParallel):
            model = model.module
        elif hasattr(model, "_orig_mod") and isinstance(getattr(model, "_orig_mod"), torch.nn.Module):
            model = model._orig_mod
        else:
            return model


def clean_state_dict(state: Mapping[str, Any]) -> Dict[str, Any]:
    """Remove leading ``module.`` / ``_orig_mod.`` (any nesting) from every key."""
    out = {}
    for key, value in state.items():
        changed = True
        while changed:
            changed = False
            for p in _PREFIXES:
                if key.startswith(p):
                    key = key[len(p):]
                    changed = True
        out[key] = value
    return out


def _plain(obj: Any) -> Any:
    """``obj`` with numpy scalars/arrays and paths turned into plain Python
    values (tensors untouched), so the file loads with ``weights_only=True``."""
    if isinstance(obj, torch.Tensor):
        return obj
    if isinstance(obj, dict):
        return {_plain(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_plain(v) for v in obj)
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if type(obj).__module__ == "numpy":
        return obj.tolist() if hasattr(obj, "tolist") else obj.item()
    return obj


def save_checkpoint(path, state: Dict[str, Any]) -> Path:
    """Atomically write ``state`` (the dict described in the module docstring)
    to ``path``; the ``model`` entry is cleaned of wrapper prefixes and the
    format/version tags are added.  Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = _plain(dict(state))
    state["format"] = FORMAT
    state["version"] = VERSION
    state["model"] = clean_state_dict(state["model"])
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def load_checkpoint(path, map_location="cpu") -> Dict[str, Any]:
    """Load and validate a checkpoint; raises :class:`CheckpointError` naming the
    file and the problem (missing, unreadable/corrupt, not a grt checkpoint,
    newer format, missing keys)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    try:
        # weights_only: a checkpoint holds tensors and plain Python values only
        # (save_checkpoint makes sure), so no pickled code is ever executed.
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # truncated zip, pickle garbage, ...
        raise CheckpointError(
            f"checkpoint {str(path)!r} is corrupt or not a torch file ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{str(path)!r} is not a grt checkpoint (no format tag {FORMAT!r})")
    if int(state.get("version", 0)) > VERSION:
        raise CheckpointError(
            f"checkpoint {str(path)!r} has format version {state.get('version')}, this grt reads <= {VERSION}"
        )
    missing = [k for k in REQUIRED_KEYS if k not in state]
    if missing:
        raise CheckpointError(f"checkpoint {str(path)!r} lacks {', '.join(missing)}")
    return state


def check_config_matches(state: Mapping[str, Any], expected: Mapping[str, Any], keys: Optional[Iterable[str]] = None, what: str = "model_config") -> None:
    """Raise :class:`CheckpointError` listing every key whose value differs
    between ``state[what]`` and ``expected`` (only ``keys`` if given)."""
    have = state.get(what, {}) or {}
    keys = list(keys) if keys is not None else sorted(set(have) | set(expected))
    diffs = []
    for k in keys:
        a, b = have.get(k, "<absent>"), expected.get(k, "<absent>")
        if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
            same = list(a) == list(b)
        else:
            same = a == b
        if not same:
            diffs.append(f"{k}: checkpoint {a!r} vs requested {b!r}")
    if diffs:
        raise CheckpointError(f"checkpoint was made with another configuration ({'; '.join(diffs)})")
