"""Evaluation: confusion matrix over all points of a split, IoU / F1 metrics,
the paper's Table I printout and a confusion-matrix PNG.

Metrics are computed from one confusion matrix accumulated over every point of
the split (never averaged per batch or per cloud).  Convention:
``cm[t, p]`` = number of points with ground-truth class ``t`` predicted as
``p`` (rows: truth, columns: prediction).  Points whose label is the ignore
index are not counted.

Per class ``c``: ``TP = cm[c, c]``, ``FP = cm[:, c].sum() - TP``,
``FN = cm[c, :].sum() - TP``;
``IoU = TP / (TP + FP + FN)``, ``F1 = 2TP / (2TP + FP + FN)``.
A class with ``TP + FP + FN == 0`` (absent from the ground truth and never
predicted) has no defined score: it is reported as ``None`` and left out of
the means.  A class absent from the ground truth but predicted somewhere
scores 0 and counts.  ``miou`` and ``f1`` are the means over the defined
classes (macro averages).

Under DDP, each rank accumulates its own matrix and :meth:`ConfusionMatrix.all_reduce`
sums them, so distributed evaluation equals single-process evaluation exactly.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Dict, Iterable, Optional, Sequence

import numpy as np
import torch

from ._io import atomic_write_text
from .data.labels import IGNORE_INDEX

__all__ = [
    "confusion_matrix",
    "ConfusionMatrix",
    "metrics_from_confusion",
    "majority_baseline",
    "format_table",
    "plot_confusion_matrix",
    "write_metrics",
    "evaluate_model",
    "PAPER_COLUMN_NAMES",
    "NonFiniteOutputError",
]

# Short column titles in the paper's Table I, keyed by grt.data.CLASS_NAMES.
PAPER_COLUMN_NAMES = {
    "static": "static",
    "car": "car",
    "pedestrian": "ped.",
    "pedestrian_group": "ped. grp.",
    "two_wheeler": "bike",
    "large_vehicle": "truck",
}


def confusion_matrix(
    pred: torch.Tensor, target: torch.Tensor, num_classes: int, ignore_index: int = IGNORE_INDEX
) -> torch.Tensor:
    """Confusion matrix of one batch.

    Args:
        pred: ``(N,)`` int predicted classes in ``[0, num_classes)``.
        target: ``(N,)`` int ground truth in ``[0, num_classes)`` or ``ignore_index``.

    Returns:
        ``(num_classes, num_classes)`` int64 on ``pred``'s device,
        ``cm[t, p]`` = count of points with truth ``t`` and prediction ``p``.
    """
    pred = torch.as_tensor(pred)
    target = torch.as_tensor(target, device=pred.device)
    if pred.shape != target.shape or pred.dim() != 1:
        raise ValueError(
            f"confusion_matrix: pred and target must both be (N,), got {tuple(pred.shape)} and {tuple(target.shape)}"
        )
    valid = target != ignore_index
    t = target[valid].long()
    p = pred[valid].long()
    if t.numel():
        bad_t = (t < 0) | (t >= num_classes)
        bad_p = (p < 0) | (p >= num_classes)
        if bool(bad_t.any()):
            raise ValueError(f"confusion_matrix: target holds values outside [0, {num_classes}) other than ignore_index")
        if bool(bad_p.any()):
            raise ValueError(f"confusion_matrix: pred holds values outside [0, {num_classes})")
    flat = torch.bincount(t * num_classes + p, minlength=num_classes * num_classes)
    return flat.reshape(num_classes, num_classes)


def _all_reduce_sum(t: torch.Tensor) -> torch.Tensor:
    """Sum ``t`` over all ranks in place (no-op without a process group)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t


class ConfusionMatrix:
    """Accumulates a confusion matrix over many batches (int64, on ``device``)."""

    def __init__(self, num_classes: int, ignore_index: int = IGNORE_INDEX, device="cpu"):
        self.num_classes = int(num_classes)
        self.ignore_index = int(ignore_index)
        self.matrix = torch.zeros(self.num_classes, self.num_classes, dtype=torch.int64, device=device)

    def update(self, pred: torch.Tensor, target: torch.Tensor) -> None:
        """Add a batch: ``pred`` ``(N,)`` classes (or ``(N, C)`` logits), ``target`` ``(N,)``."""
        if pred.dim() == 2:
            pred = pred.argmax(dim=1)
        cm = confusion_matrix(pred, target.to(pred.device), self.num_classes, self.ignore_index)
        self.matrix += cm.to(self.matrix.device)

    def all_reduce(self) -> "ConfusionMatrix":
        """Sum the matrices of all ranks in place (no-op without a process group)."""
        _all_reduce_sum(self.matrix)
        return self

    def compute(self, class_names: Optional[Sequence[str]] = None) -> dict:
        return metrics_from_confusion(self.matrix, class_names)


def _safe_div(num: float, den: float) -> Optional[float]:
    return None if den == 0 else num / den


def metrics_from_confusion(cm, class_names: Optional[Sequence[str]] = None) -> dict:
    """Metrics from a confusion matrix ``cm[t, p]`` (see the module docstring).

    Returns a JSON-ready dict::

        {"miou": float, "f1": float, "accuracy": float, "num_points": int,
         "per_class": {name: {"iou", "f1", "precision", "recall", "support", "predicted"}},
         "confusion_matrix": [[...], ...], "class_names": [...]}

    Scores are fractions in [0, 1]; undefined ones are ``None``; ``miou``/``f1``
    are NaN only when no class is defined (empty split).
    """
    m = np.asarray(torch.as_tensor(cm).detach().cpu().numpy(), dtype=np.int64)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"metrics_from_confusion: cm must be square (C, C), got shape {m.shape}")
    c = m.shape[0]
    names = list(class_names) if class_names is not None else [str(i) for i in range(c)]
    if len(names) != c:
        raise ValueError(f"metrics_from_confusion: {len(names)} class names for a {c}x{c} matrix")
    tp = np.diag(m).astype(np.int64)
    support = m.sum(axis=1)
    predicted = m.sum(axis=0)
    fp = predicted - tp
    fn = support - tp
    per_class = {}
    ious, f1s = [], []
    for i, name in enumerate(names):
        iou = _safe_div(float(tp[i]), float(tp[i] + fp[i] + fn[i]))
        f1 = _safe_div(2.0 * tp[i], float(2 * tp[i] + fp[i] + fn[i]))
        per_class[name] = {
            "iou": iou,
            "f1": f1,
            "precision": _safe_div(float(tp[i]), float(predicted[i])),
            "recall": _safe_div(float(tp[i]), float(support[i])),
            "support": int(support[i]),
            "predicted": int(predicted[i]),
        }
        if iou is not None:
            ious.append(iou)
            f1s.append(f1)
    total = int(m.sum())
    return {
        "miou": float(np.mean(ious)) if ious else float("nan"),
        "f1": float(np.mean(f1s)) if f1s else float("nan"),
        "accuracy": float(tp.sum() / total) if total else float("nan"),
        "num_points": total,
        "per_class": per_class,
        "confusion_matrix": m.tolist(),
        "class_names": names,
    }


def majority_baseline(cm, class_names: Optional[Sequence[str]] = None) -> dict:
    """Metrics of the trivial predictor that outputs the most frequent true class
    (``static`` on radar data) for every point of the same split."""
    m = np.asarray(torch.as_tensor(cm).cpu().numpy(), dtype=np.int64)
    support = m.sum(axis=1)
    base = np.zeros_like(m)
    base[:, int(np.argmax(support))] = support
    return metrics_from_confusion(base, class_names)


def _pct(x) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{100.0 * x:.1f}"


def format_table(rows: Dict[str, dict], class_order: Optional[Sequence[str]] = None) -> str:
    """Render metrics in the layout of the paper's Table I.

    Args:
        rows: ``{method name: metrics dict}`` (from :func:`metrics_from_confusion`).
        class_order: class names in column order; default: static first, then
            the moving classes as in the paper (car, ped., ped. grp., bike, truck).

    Returns:
        A fixed-width text table: ``Method | mIoU | F1 | IoU per class | F1 per class``
        in percent with one decimal; ``-`` for an undefined score.
    """
    first = next(iter(rows.values()))
    names = list(first["per_class"].keys())
    if class_order is None:
        preferred = ["static", "car", "pedestrian", "pedestrian_group", "two_wheeler", "large_vehicle"]
        class_order = [n for n in preferred if n in names] + [n for n in names if n not in preferred]
    short = [PAPER_COLUMN_NAMES.get(n, n) for n in class_order]
    mw = max(6, max(len(k) for k in rows))
    cw = max(6, max(len(s) for s in short))
    group_w = len(class_order) * (cw + 1) - 1
    head1 = f"{'':<{mw}} | {'':>5} {'':>5} | {'IoU':^{group_w}} | {'F1':^{group_w}}"
    head2 = (
        f"{'Method':<{mw}} | {'mIoU':>5} {'F1':>5} | "
        + " ".join(f"{s:>{cw}}" for s in short)
        + " | "
        + " ".join(f"{s:>{cw}}" for s in short)
    )
    lines = [head1, head2, "-" * len(head2)]
    for method, met in rows.items():
        pc = met["per_class"]
        ious = " ".join(f"{_pct(pc[n]['iou']):>{cw}}" for n in class_order)
        f1s = " ".join(f"{_pct(pc[n]['f1']):>{cw}}" for n in class_order)
        lines.append(f"{method:<{mw}} | {_pct(met['miou']):>5} {_pct(met['f1']):>5} | {ious} | {f1s}")
    return "\n".join(lines)


def plot_confusion_matrix(cm, class_names: Sequence[str], path, title: Optional[str] = None) -> Path:
    """Write the confusion matrix as a PNG: cells coloured by the row-normalised
    fraction (recall per true class, log-free), annotated with the percentage
    and raw count.  Returns the path."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    m = np.asarray(torch.as_tensor(cm).cpu().numpy(), dtype=np.int64)
    rows = m.sum(axis=1, keepdims=True)
    frac = np.divide(m, rows, out=np.zeros(m.shape, dtype=np.float64), where=rows > 0)
    short = [PAPER_COLUMN_NAMES.get(n, n) for n in class_names]
    fig, ax = plt.subplots(figsize=(1.3 * len(short) + 2.5, 1.1 * len(short) + 2.0), dpi=110)
    im = ax.imshow(frac, cmap="Blues", vmin=0.0, vmax=1.0)
    ax.set_xticks(range(len(short)), short, rotation=30, ha="right")
    ax.set_yticks(range(len(short)), short)
    ax.set_xlabel("predicted")
    ax.set_ylabel("ground truth")
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            colour = "white" if frac[i, j] > 0.55 else "black"
            ax.text(j, i, f"{100 * frac[i, j]:.1f}%\n{m[i, j]}", ha="center", va="center", fontsize=7, color=colour)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="fraction of true class")
    ax.set_title(title or "confusion matrix (rows: truth)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def json_clean(x):
    """``x`` with every NaN or infinite float (in dicts, lists, tuples) as ``None``: JSON has no
    such numbers, and strict readers refuse Python's ``NaN`` / ``Infinity``."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: json_clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_clean(v) for v in x]
    return x


def write_metrics(metrics: dict, path) -> Path:
    """Write ``metrics`` as JSON (NaN and inf -> null), atomically."""
    return atomic_write_text(path, json.dumps(json_clean(metrics), indent=2))


class NonFiniteOutputError(RuntimeError):
    """The model produced NaN/inf logits, so its metrics would be meaningless."""


def amp_enabled(device, amp_dtype: Optional[torch.dtype]) -> bool:
    """Whether autocast to ``amp_dtype`` runs on ``device``: CUDA bf16 or fp16; CPU bf16 only (the one
    reduced type with fast CPU GEMMs; the fused CPU attention computes in float32 under it)."""
    kind = torch.device(device).type
    return amp_dtype is not None and (kind == "cuda" or (kind == "cpu" and amp_dtype == torch.bfloat16))


def cpu_has_native_bf16() -> bool:
    """Whether this CPU multiplies bf16 in hardware (AVX-512 BF16 or AMX tiles).  Without either,
    oneDNN emulates the bf16 GEMMs: a bf16-autocast training step of the paper's network took
    47 s on a 2-core AMD EPYC (Zen 3, AVX2) against 3 s in float32 (``benchmarks/RESULTS.md``,
    sixteenth session), where a Sapphire Rapids Xeon (AMX) ran it 1.3x faster than float32."""
    probes = (getattr(torch.cpu, "_is_avx512_bf16_supported", None), getattr(torch.cpu, "_is_amx_tile_supported", None))
    return any(bool(p()) for p in probes if p is not None)


def amp_context(device, amp_dtype: Optional[torch.dtype], *, cache_enabled: bool = True):
    """``torch.autocast`` to ``amp_dtype`` on ``device`` where :func:`amp_enabled`, else a no-op context.
    ``cache_enabled=False`` (inside a CUDA graph capture) casts the weights anew at every use."""
    kind = torch.device(device).type
    return torch.autocast(kind if kind in ("cuda", "cpu") else "cpu", dtype=amp_dtype,
                          enabled=amp_enabled(device, amp_dtype), cache_enabled=cache_enabled)


def _forward(model: torch.nn.Module, compile: bool):
    """``forward(model, points, features, offset, kwargs) -> (logits, labels)``: the model as given,
    or (``compile``) its compiled forward, which takes the sample counts from ``kwargs``."""
    if not compile:
        def eager(net, points, features, offset, kw):
            logits = net(points, features, offset, **kw)
            return logits, logits.argmax(dim=1)
        return eager
    from .predictor import CompiledForward

    compiled = CompiledForward(model, compile=True)
    return lambda net, points, features, offset, kw: compiled(points, features, offset, kw["num_samples"])


@torch.no_grad()
def evaluate_model(
    model: torch.nn.Module,
    loader: Iterable[dict],
    *,
    num_classes: int,
    device,
    normalizer=None,
    ignore_index: int = IGNORE_INDEX,
    amp_dtype: Optional[torch.dtype] = None,
    on_batch=None,
    progress: bool = False,
    compile: bool = False,
) -> ConfusionMatrix:
    """Run ``model`` over ``loader`` (batches from ``grt.data.collate``) and
    accumulate the confusion matrix of every point, all-reduced over ranks.

    ``normalizer`` (a ``grt.data.FeatureNormalizer``) is applied to the
    features; ``on_batch(batch, pred_cpu)`` is called per batch if given
    (``pred_cpu``: ``(N,)`` int64 CPU tensor), e.g. to collect predictions.

    Raises :class:`NonFiniteOutputError` (on every rank) if any logit of the
    split is NaN or infinite -- non-finite weights or inputs -- instead of
    returning metrics of garbage predictions.  The count is kept on the device
    and read once at the end (no extra synchronisation per batch).

    ``compile=True`` runs the forward of a ``grt.nn.GaussianRadarTransformer``
    through ``torch.compile`` (inductor, fullgraph, the per-level sample counts
    from the loader's CPU offsets), the compiled path of ``grt.Predictor``
    (:class:`grt.predictor.CompiledForward`; a failed compilation warns and runs
    eagerly).  Eval batches differ in their sample counts, so no CUDA graph is
    captured here.
    """
    was_training = model.training
    model.eval()
    cmat = ConfusionMatrix(num_classes, ignore_index, device=device)
    non_finite = torch.zeros((), dtype=torch.int64, device=device)
    it = loader
    if progress:
        from tqdm import tqdm

        it = tqdm(loader, desc="eval", leave=False, dynamic_ncols=True)
    from .checkpoint import unwrap_model

    counts_of = getattr(unwrap_model(model), "sample_counts", None)
    forward = _forward(unwrap_model(model), compile and counts_of is not None)
    try:
        for batch in it:
            # per-level sample counts from the loader's CPU offsets: no device->host sync
            kw = {"num_samples": counts_of(batch["offset"])} if counts_of is not None else {}
            feats = batch["features"]
            if normalizer is not None:  # applied on the host, where the normaliser lives
                feats = normalizer(feats)
            points = batch["points"].to(device, non_blocking=True)
            feats = feats.to(device, non_blocking=True)
            offset = batch["offset"].to(device, non_blocking=True)
            labels = batch["labels"].to(device, non_blocking=True)
            with amp_context(device, amp_dtype):
                logits, pred = forward(model, points, feats, offset, kw)
            non_finite += (~torch.isfinite(logits)).any(dim=1).sum()
            cmat.update(pred, labels)
            if on_batch is not None:
                on_batch(batch, pred.cpu())
    finally:
        model.train(was_training)
    bad = int(_all_reduce_sum(non_finite))
    if bad:
        raise NonFiniteOutputError(
            f"the model gave NaN/inf logits for {bad} points of the split: its weights or inputs are not "
            "finite, so no metrics are reported")
    cmat.all_reduce()
    return cmat
