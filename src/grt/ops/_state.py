"""Switch between the compiled kernels and their pure-PyTorch twins."""

import contextlib
import threading

_local = threading.local()


def reference_enabled() -> bool:
    """True inside :func:`use_reference` (on this thread)."""
    return getattr(_local, "reference", False)


@contextlib.contextmanager
def use_reference(enabled: bool = True):
    """Run every ``grt.ops`` function on its pure-PyTorch twin in ``grt.ops.reference``.

    Used to compare whole networks against the slow, obviously correct
    implementations::

        with grt.ops.use_reference():
            ref_logits = model(points, features, offset)
    """
    previous = reference_enabled()
    _local.reference = enabled
    try:
        yield
    finally:
        _local.reference = previous
