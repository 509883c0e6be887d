"""One BLAS thread for the simulator's numerical work.

Why: the renderer's matrix products are small (cosine-sum rasters, ray rotations), and
OpenBLAS's worker threads spin for a while after each one. On a 2-CPU machine that spinning
took the other CPU from the rest of the render: the demo campaign wrote in 19.7 s of wall time
with the default threads and 17.3 s with one (threadpoolctl, a well-kept library, switches it
per call without touching the environment).
"""
from __future__ import annotations

import functools

_controller = None


def one_blas_thread():
    """A context manager limiting BLAS libraries to one thread (restored on exit).

    Examples
    --------
    >>> import numpy as np
    >>> with one_blas_thread():
    ...     float((np.ones((2, 3)) @ np.ones((3, 2)))[0, 0])
    3.0
    """
    global _controller
    if _controller is None:
        from threadpoolctl import ThreadpoolController
        _controller = ThreadpoolController()
    return _controller.limit(limits=1, user_api="blas")


def single_blas_thread(fn):
    """Decorator: run ``fn`` under :func:`one_blas_thread`."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with one_blas_thread():
            return fn(*args, **kwargs)
    return wrapper
