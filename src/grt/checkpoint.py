"""Checkpoints: atomic save, validated load, and the one way to get a model back.

A checkpoint is one ``torch.save`` file holding a dict of tensors and plain values
(it loads with ``weights_only=True``)::

    {"format": "grt-checkpoint", "version": 2,
     "model": state_dict (unwrapped: no "module." / "_orig_mod." prefixes; it holds
              the input normaliser's buffers input_norm.mean / input_norm.std),
     "model_config": ModelConfig.to_dict(),
     "optimizer": ..., "scheduler": ..., "scaler": ... or None,
     "epoch": completed epochs, "step_in_epoch": batches done in the current epoch,
     "global_step": int, "skipped_nonfinite": batches skipped for a non-finite loss,
     "train_config": TrainConfig.to_dict(),
     "class_names": [...], "features": [...],
     "best_miou": float, "metrics": last validation metrics or None}

Version 1 files (the normaliser beside the model as ``"normalizer": {"mean",
"std", ...}``, a flat ``train_config``) are upgraded on load.  Writes go through
:func:`grt._io.atomic_path`, so a crash never leaves a truncated checkpoint under
the final name and temporaries of killed writers are removed.
:func:`load_checkpoint` raises :class:`CheckpointError` with a one-line reason
for a missing, corrupt or foreign file; :func:`load_model` rebuilds the network.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from pathlib import Path
from typing import Any, Dict, Iterable, Mapping, Optional

import torch

from ._io import atomic_path

__all__ = [
    "CheckpointError",
    "FORMAT",
    "VERSION",
    "unwrap_model",
    "clean_state_dict",
    "nonfinite_entry",
    "save_checkpoint",
    "load_checkpoint",
    "load_model",
    "check_config_matches",
]

FORMAT = "grt-checkpoint"
VERSION = 2
REQUIRED_KEYS = ("model", "model_config", "epoch", "class_names")
_PREFIXES = ("module.", "_orig_mod.")
_MODEL_KEYS_V1 = ("widths", "ads", "aus", "attention", "num_neighbors")  # flat in a v1 train_config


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


def nonfinite_entry(state: Mapping[str, torch.Tensor]) -> Optional[str]:
    """Name of the first floating tensor of ``state`` holding NaN or inf, else ``None``."""
    for name, t in state.items():
        if isinstance(t, torch.Tensor) and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            return name
    return None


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
    state = _plain(dict(state))
    state["format"] = FORMAT
    state["version"] = VERSION
    state["model"] = clean_state_dict(state["model"])
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
    return path


def _read(path: Path, map_location) -> Any:
    if not zipfile.is_zipfile(path):  # torch.save writes zip archives; a truncated one loses its directory
        raise CheckpointError(f"checkpoint {str(path)!r} is corrupt or not a grt checkpoint "
                              f"(not a complete torch.save file)")
    try:
        # weights_only: a checkpoint holds tensors and plain Python values only
        # (save_checkpoint makes sure), so no pickled code is ever executed.
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:  # a torch file holding arbitrary Python objects
        raise CheckpointError(f"{str(path)!r} is not a grt checkpoint (it holds pickled Python objects; "
                              f"grt checkpoints hold tensors and plain values only)") from None
    except Exception as exc:  # damaged archive members, ...
        if _is_pt2_package(path):
            raise CheckpointError(f"{str(path)!r} is a .pt2 package (grt export's output: a torch.export program "
                                  f"or an AOTInductor package), not a grt checkpoint: run it with torch.export.load(path).module() "
                                  f"or torch._inductor.aoti_load_package(path), or pass grt train's best.pt or "
                                  f"last.pt") from None
        raise CheckpointError(f"checkpoint {str(path)!r} is corrupt ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else ''})") from None


def _is_pt2_package(path: Path) -> bool:
    """Whether ``path`` is a PT2 archive (``torch.export.save`` / AOTInductor): a zip whose top folder
    holds an ``archive_format`` entry."""
    try:
        with zipfile.ZipFile(path) as z:
            return any(n.count("/") == 1 and n.endswith("/archive_format") for n in z.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def load_checkpoint(path, map_location="cpu") -> Dict[str, Any]:
    """Load and validate a checkpoint (version 1 upgraded to 2); raises :class:`CheckpointError`
    naming the file and the problem (missing, corrupt, not a grt checkpoint, newer format,
    missing keys)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    state = _read(path, map_location)
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{str(path)!r} is not a grt checkpoint (no format tag {FORMAT!r})")
    if int(state.get("version", 0)) > VERSION:
        raise CheckpointError(
            f"checkpoint {str(path)!r} has format version {state.get('version')}, this grt reads <= {VERSION}"
        )
    missing = [k for k in REQUIRED_KEYS if k not in state]
    if missing:
        raise CheckpointError(f"checkpoint {str(path)!r} lacks {', '.join(missing)}")
    return _upgrade(state) if int(state.get("version", 0)) < 2 else state


def _upgrade(state: Dict[str, Any]) -> Dict[str, Any]:
    """A version-1 checkpoint in the version-2 layout: the separate normaliser becomes the
    model's ``input_norm`` buffers, the flat train config gets its ``model`` table."""
    state = dict(state)
    norm = state.pop("normalizer", None)
    channels = int(state["model_config"].get("in_channels", 4))
    mean = norm["mean"] if norm is not None else [0.0] * channels
    std = norm["std"] if norm is not None else [1.0] * channels
    state["model"] = {**state["model"], "input_norm.mean": torch.tensor(mean, dtype=torch.float32),
                      "input_norm.std": torch.tensor(std, dtype=torch.float32)}
    tc = dict(state.get("train_config") or {})
    if tc:
        for key in _MODEL_KEYS_V1:
            tc.pop(key, None)
        tc["model"] = dict(state["model_config"])
        state["train_config"] = tc
    state["version"] = 2
    return state


def load_model(path, device="cpu"):
    """The network of a checkpoint, on ``device`` in eval mode, right on raw features ->
    ``(model, checkpoint dict)``.  Raises :class:`CheckpointError` when the file is bad, its
    config cannot be built, its weights do not fit or hold NaN/inf, or its normaliser's std
    is not positive."""
    from .nn.model import GaussianRadarTransformer, ModelConfig

    state = load_checkpoint(path, map_location="cpu")
    try:
        model = GaussianRadarTransformer(ModelConfig.from_dict(state["model_config"]))
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} has a model config this grt cannot build: {exc}") from None
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        raise CheckpointError(
            f"checkpoint {str(path)!r}: weights do not fit its model config ({str(exc).splitlines()[0]})"
        ) from None
    bad = nonfinite_entry(state["model"])
    if bad is not None:
        raise CheckpointError(f"checkpoint {str(path)!r} holds non-finite weights ({bad} holds NaN or inf); "
                              f"its predictions would be meaningless")
    if not bool((model.input_norm.std > 0).all()):
        raise CheckpointError(f"checkpoint {str(path)!r}: its input normaliser has a std <= 0 "
                              f"({model.input_norm.std.tolist()})")
    _check_names(path, state, model)
    return model.to(device).eval(), state


def _check_names(path, state: Mapping[str, Any], model) -> None:
    """The checkpoint's class names (one per output) and feature names (known radar fields, one
    per input, distinct) fit its model, else :class:`CheckpointError`: a label would otherwise
    index a wrong or missing name."""
    from .data.labels import FEATURE_NAMES

    names = state["class_names"]
    if not isinstance(names, (list, tuple)) or len(names) != model.num_classes \
            or not all(isinstance(n, str) for n in names):
        raise CheckpointError(f"checkpoint {str(path)!r}: class_names {names!r} must be {model.num_classes} "
                              f"strings, one per output of its model")
    features = state.get("features") or (state.get("train_config") or {}).get("features")
    if features is not None and (not isinstance(features, (list, tuple)) or len(features) != model.in_channels
                                 or len(set(features)) != len(features)
                                 or any(f not in FEATURE_NAMES for f in features)):
        raise CheckpointError(f"checkpoint {str(path)!r}: features {features!r} must be {model.in_channels} "
                              f"distinct names from {', '.join(FEATURE_NAMES)}, one per input of its model")


def _flat(d: Mapping[str, Any], prefix: str = "") -> Dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v
    return out


def check_config_matches(state: Mapping[str, Any], expected: Mapping[str, Any], keys: Optional[Iterable[str]] = None,
                         what: str = "model_config") -> None:
    """Raise :class:`CheckpointError` listing every option whose value differs between
    ``state[what]`` and ``expected`` (only ``keys``, and the fields of nested tables under
    them, if given)."""
    have, want = _flat(state.get(what, {}) or {}), _flat(expected)
    names = sorted(set(have) | set(want))
    if keys is not None:
        keys = list(keys)
        names = [n for n in names if any(n == k or n.startswith(k + ".") for k in keys)]
    diffs = [f"{n}: checkpoint {have.get(n, '<absent>')!r} vs requested {want.get(n, '<absent>')!r}"
             for n in names if have.get(n, "<absent>") != want.get(n, "<absent>")]
    if diffs:
        raise CheckpointError(f"checkpoint was made with another configuration ({'; '.join(diffs)})")
