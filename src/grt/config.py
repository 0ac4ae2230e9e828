"""The configuration of a training run: :class:`TrainConfig` (which nests the
network's :class:`grt.nn.model.ModelConfig`), config files and their merge with
the command line.

A config file holds the fields of :class:`TrainConfig`, the model's under a
``model`` table, in YAML (``.yaml``/``.yml``, needs PyYAML: ``pip install
grt[yaml]``), TOML (``.toml``, Python 3.11+) or JSON (``.json``)::

    # run.yaml
    data: /data/radarscenes
    out: runs/grt
    epochs: 50
    model:
      widths: [32, 64, 128, 256, 512]
      num_neighbors: 16

``grt train --config run.yaml --epochs 10`` takes the defaults, then the file,
then the flags given on the command line.  ``config.json`` in a run directory
is such a file.  ``model.in_channels`` follows ``features`` and
``model.num_classes`` the class list of ``grt.data.labels``; a file may leave
them out (if it gives them, they must agree).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

from .data.labels import CLASS_NAMES, FEATURE_NAMES
from .nn.model import ModelConfig

__all__ = ["TrainConfig", "ON_NONFINITE", "RUN_DEFINING", "parse_features", "read_config_file", "merge_options"]

#: What training does on a non-finite loss: stop with an error, or skip the batch and count it.
ON_NONFINITE = ("stop", "skip")
#: Options that define a run: resuming with another value is refused (``epochs`` may grow).  The
#: validation split and its limit are among them: best.pt is chosen by comparing epochs on them.
RUN_DEFINING = ("batch_size", "lr", "momentum", "weight_decay", "seed", "features", "augment", "limit_train",
                "val_split", "limit_val", "model")


def parse_features(spec) -> Tuple[str, ...]:
    """``"x,y,v,rcs"`` (or a sequence) -> validated tuple of feature names."""
    names = tuple(s.strip() for s in spec.split(",")) if isinstance(spec, str) else tuple(spec)
    if not names or any(n not in FEATURE_NAMES for n in names) or len(set(names)) != len(names):
        raise ValueError(f"--features must be distinct names from {','.join(FEATURE_NAMES)}, got {spec!r}")
    return names


def _check(ok: bool, flag: str, value, need: str) -> None:
    if not ok:
        raise ValueError(f"{flag} must be {need}, got {value!r}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


#: ``torch.compile`` modes of ``grt train --compile-mode``.
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune-no-cudagraphs")


@dataclass
class TrainConfig:
    """All options of ``grt train`` (see ``grt train --help`` for each); checked when made."""

    data: str = ""
    out: str = "runs/grt"
    epochs: int = 50
    batch_size: int = 32
    lr: float = 0.05
    momentum: float = 0.9
    weight_decay: float = 1e-4
    device: str = "auto"
    resume: bool = False
    overwrite: bool = False
    amp: bool = False
    amp_dtype: str = "bf16"
    compile: bool = False
    compile_mode: str = "default"
    bucket_points: int = 0
    cuda_graphs: bool = False
    tf32: bool = False
    workers: Union[int, str] = "auto"
    cache: bool = False
    seed: int = 0
    features: Tuple[str, ...] = ("x", "y", "v", "rcs")
    augment: bool = True
    val_split: str = "val"
    val_every: int = 1
    patience: int = 0
    log_every: int = 50
    max_steps: Optional[int] = None
    limit_train: Optional[int] = None
    limit_val: Optional[int] = None
    normalizer_items: Optional[int] = 5000
    cache_dir: Optional[str] = None
    on_nonfinite: str = "stop"
    tensorboard: bool = False
    progress: bool = True
    quiet: bool = False
    model: ModelConfig = field(default_factory=ModelConfig)

    def __post_init__(self):
        self.features = parse_features(self.features)
        for name in ("epochs", "batch_size", "val_every", "log_every"):
            v = getattr(self, name)
            _check(_is_int(v) and v >= 1, f"--{name.replace('_', '-')}", v, "an int >= 1")
        _check(self.workers == "auto" or (_is_int(self.workers) and self.workers >= 0), "--workers", self.workers,
               "an int >= 0 or 'auto'")
        _check(_is_int(self.patience) and self.patience >= 0, "--patience", self.patience, "an int >= 0")
        _check(self.max_steps is None or (_is_int(self.max_steps) and self.max_steps >= 0), "--max-steps",
               self.max_steps, "an int >= 0")
        for name in ("limit_train", "limit_val", "normalizer_items"):
            v = getattr(self, name)
            _check(v is None or (_is_int(v) and v >= 1), f"--{name.replace('_', '-')}", v, "an int >= 1")
        _check(_finite(self.lr) and self.lr > 0, "--lr", self.lr, "a finite number > 0")
        _check(_finite(self.momentum) and 0 <= self.momentum < 1, "--momentum", self.momentum, "in [0, 1)")
        _check(_finite(self.weight_decay) and self.weight_decay >= 0, "--weight-decay", self.weight_decay,
               "a finite number >= 0")
        _check(self.amp_dtype in ("bf16", "fp16"), "--amp-dtype", self.amp_dtype, "bf16 or fp16")
        _check(self.compile_mode in COMPILE_MODES, "--compile-mode", self.compile_mode, " or ".join(COMPILE_MODES))
        _check(self.compile or self.compile_mode == "default", "--compile-mode", self.compile_mode,
               "default without --compile (it is torch.compile's mode; without --compile it would be ignored)")
        _check(_is_int(self.bucket_points) and self.bucket_points >= 0, "--bucket-points", self.bucket_points,
               "an int >= 0 (0: no size buckets)")
        for f in dataclasses.fields(self):  # a config file's "no" or "false" is a true string: refused
            if f.type in (bool, "bool"):
                v = getattr(self, f.name)
                _check(isinstance(v, bool), f"--{f.name.replace('_', '-')}", v, "true or false")
        if self.cuda_graphs:
            _check(self.bucket_points > 0, "--bucket-points", self.bucket_points,
                   "> 0 with --cuda-graphs (a graph needs the static shapes of size buckets; e.g. 1024)")
            _check(not self.compile, "--compile", self.compile,
                   "off with --cuda-graphs (for compiled graphs use --compile --compile-mode reduce-overhead)")
            _check(not (self.amp and self.amp_dtype == "fp16"), "--amp-dtype", self.amp_dtype,
                   "bf16 with --cuda-graphs --amp (fp16's gradient scaler reads the device every step)")
        _check(not (self.resume and self.overwrite), "--overwrite", self.overwrite,
               "off with --resume (--resume continues the run in --out, --overwrite starts it over)")
        _check(self.on_nonfinite in ON_NONFINITE, "--on-nonfinite", self.on_nonfinite, " or ".join(ON_NONFINITE))
        _check(isinstance(self.model, ModelConfig), "model", self.model, "a grt.nn.model.ModelConfig")
        self.model = dataclasses.replace(self.model, in_channels=len(self.features), num_classes=len(CLASS_NAMES))

    def to_dict(self) -> Dict[str, Any]:
        """Plain JSON values (tuples as lists): a valid config file's content."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "config") -> "TrainConfig":
        """A config from :meth:`to_dict`'s layout (a config file, a checkpoint's ``train_config``);
        an unknown or inconsistent option raises ``ValueError`` naming it and ``source``."""
        d = dict(d)
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"{source}: unknown option(s) {', '.join(unknown)}")
        model = dict(d.pop("model", None) or {})
        try:
            for key in ("lr", "momentum", "weight_decay"):  # PyYAML reads 5e-2 (no dot) as a string
                if isinstance(d.get(key), str):
                    d[key] = _float(d[key], key)
            features = parse_features(d.get("features", cls.features))
            derived = {"in_channels": len(features), "num_classes": len(CLASS_NAMES)}
            for key, want in derived.items():
                if key in model and model[key] != want:
                    raise ValueError(f"model.{key} is {model[key]!r} but must be {want} (it follows "
                                     f"{'features' if key == 'in_channels' else 'the class list'})")
            return cls(**d, model=ModelConfig.from_dict({**model, **derived}))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source}: {exc}") from None


def _float(text: str, key: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{key} must be a number, got {text!r}") from None


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def read_config_file(path) -> Dict[str, Any]:
    """The options in a YAML, TOML or JSON file (by suffix) as a dict; ``ValueError`` naming the
    file when it cannot be read or parsed."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".yaml", ".yml", ".toml", ".json"):
        raise ValueError(f"--config {str(path)!r}: expected a .yaml, .yml, .toml or .json file")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"--config {str(path)!r}: cannot read it ({exc.strerror or exc})") from None
    try:
        data = _parse(raw, suffix)
    except ImportError as exc:
        raise ValueError(f"--config {str(path)!r}: {exc}") from None
    except Exception as exc:  # each parser has its own error type
        raise ValueError(f"--config {str(path)!r} is not valid {suffix[1:].upper()}: "
                         f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    if not isinstance(data, dict):
        raise ValueError(f"--config {str(path)!r} must hold a mapping of options, got {type(data).__name__}")
    return data


def _parse(raw: bytes, suffix: str):
    if suffix == ".json":
        return json.loads(raw)
    if suffix == ".toml":
        try:
            import tomllib
        except ImportError:
            raise ImportError("TOML config files need Python 3.11 or later (tomllib); use YAML or JSON") from None
        return tomllib.loads(raw.decode("utf-8"))
    try:
        import yaml
    except ImportError:
        raise ImportError("YAML config files need PyYAML: pip install 'grt[yaml]' (or pyyaml)") from None
    return yaml.safe_load(raw) or {}


def merge_options(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> Dict[str, Any]:
    """``base`` updated by ``overrides``; their ``model`` tables are merged key by key."""
    out = {**base, **overrides}
    if "model" in base or "model" in overrides:
        out["model"] = {**(base.get("model") or {}), **(overrides.get("model") or {})}
    return out
