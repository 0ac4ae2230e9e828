"""Pure-PyTorch twin of :func:`grt.ops.gaussian_vector_attention`.

Slow and memory hungry on purpose: it gathers ``k[idx]``, ``v[idx]`` into
``(N, K, C)`` tensors and writes the formula of docs/ops.md out literally, so
it is easy to check by eye.  Differentiable through ordinary autograd.
"""

from __future__ import annotations

import torch

__all__ = ["gaussian_vector_attention"]


def gaussian_vector_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    pe: torch.Tensor,
    idx: torch.Tensor,
    mode: str = "gaussian",
    pe_in_value: bool = True,
    **_ignored,
) -> torch.Tensor:
    """Vector attention over a neighbour list (reference implementation).

    Args:
        q: ``(N, C)`` queries, one row per query point.
        k: ``(M, C)`` keys, one row per key point (``M == N`` for self-attention).
        v: ``(M, C)`` values, rows aligned with ``k``.
        pe: ``(N, K, C)`` positional encoding of each (query, neighbour) pair.
        idx: ``(N, K)`` int64, row of ``k``/``v`` of neighbour ``j`` of query
            ``n``; ``-1`` marks "no neighbour" (such entries take no part).
        mode: ``"gaussian"``: weights ``exp(-z**2 / 2)`` with
            ``z = q[n] - k[idx[n, j]] + pe[n, j]`` per channel;
            ``"softmax"``: softmax of ``z`` over the valid neighbours ``j``.
        pe_in_value: add ``pe[n, j]`` to the value ``v[idx[n, j]]``.

    Returns:
        ``(N, C)``: ``out[n] = sum_j a[n, j] * (v[idx[n, j]] (+ pe[n, j]))``;
        a row without any valid neighbour is 0.
    """
    if mode not in ("gaussian", "softmax"):
        raise ValueError(f"gaussian_vector_attention: mode must be 'gaussian' or 'softmax', got {mode!r}")
    n, kk = idx.shape
    c = q.shape[1]
    if n == 0 or kk == 0:
        return q.new_zeros((n, c)) + 0 * (q.sum() + k.sum() + v.sum() + pe.sum())
    valid = (idx >= 0)[..., None]  # (N, K, 1)
    safe = idx.clamp_min(0)
    if k.shape[0] == 0:  # every neighbour must be -1 then
        kg = q.new_zeros((n, kk, c))
        vg = q.new_zeros((n, kk, c))
    else:
        kg = k[safe]  # (N, K, C)
        vg = v[safe]
    z = q[:, None, :] - kg + pe
    if mode == "gaussian":
        a = torch.where(valid, torch.exp(-0.5 * z * z), torch.zeros((), dtype=z.dtype, device=z.device))
    else:
        neg_inf = torch.full((), float("-inf"), dtype=z.dtype, device=z.device)
        zm = torch.where(valid, z, neg_inf)
        # rows with no valid neighbour: a finite dummy row, masked to 0 below
        any_valid = valid.any(dim=1, keepdim=True)  # (N, 1, 1)
        zm = torch.where(any_valid, zm, torch.zeros((), dtype=z.dtype, device=z.device))
        a = torch.softmax(zm, dim=1)
        a = torch.where(valid, a, torch.zeros((), dtype=z.dtype, device=z.device))
    value = vg + pe if pe_in_value else vg
    return (a * value).sum(dim=1)
