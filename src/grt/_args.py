"""argparse option types shared by ``grt``'s commands (``grt.cli``, ``grt synth``): each raises
``argparse.ArgumentTypeError``, so that argparse names the option in its one-line error."""

from __future__ import annotations

import argparse
from typing import Optional


def int_in(lo: int, hi: Optional[int] = None):
    """argparse type: an int in ``[lo, hi]`` (no upper bound without ``hi``)."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            bound = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
            raise argparse.ArgumentTypeError(f"expected an integer {bound}, got {v}")
        return v
    return parse
