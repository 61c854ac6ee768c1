"""Elementary functions that give the same bits on every x86-64 CPU, for the dataset build.

NumPy dispatches float64 ``power``, ``arctan2``, ``exp``, ``log``, ``arccos``, ``cbrt`` (and
more) to vectorised kernels chosen by the CPU at run time: with AVX-512 they are other code
than on an AVX2 CPU, and differ in the last bit. A build that feeds such a value into geometry
(a bowl profile's ``s ** p``) then writes other digits: the same recipe and package versions
gave Kitchen two content hashes on two machines. These functions evaluate the C library's
scalar functions element by element, what NumPy does on CPUs without those kernels, so
NumPy's SIMD kernels no longer reach the build (the C library may still pick its own FMA
variants, the same on every x86-64 CPU since 2013). They are meant for the small arrays of
shape generation and pose computation, not for per-step numerics. ``sin`` and ``cos`` match
NumPy's today and are here so the build uses one source for all of them.
"""

from __future__ import annotations

import ctypes
import math
from typing import Callable

import numpy as np

__all__ = ["arccos", "arctan2", "cbrt", "cos", "exp", "hypot", "log", "power", "sin"]


def _elementwise(fn: Callable[..., float], name: str) -> Callable[..., np.ndarray | float]:
    def f(*args):
        arrays = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in args))
        flat = [a.ravel() for a in arrays]
        out = np.fromiter((fn(*xs) for xs in zip(*flat)), dtype=np.float64, count=arrays[0].size)
        return out.reshape(arrays[0].shape) if arrays[0].ndim else float(out[0])

    f.__name__ = f.__qualname__ = name
    f.__doc__ = (f"``math.{fn.__name__}`` element by element (broadcasting like NumPy); a float for scalar "
                 f"input. Same bits on every CPU, unlike ``numpy.{name}``.")
    return f


sin = _elementwise(math.sin, "sin")
cos = _elementwise(math.cos, "cos")
arccos = _elementwise(math.acos, "arccos")
arctan2 = _elementwise(math.atan2, "arctan2")
exp = _elementwise(math.exp, "exp")
log = _elementwise(math.log, "log")
_pow = _elementwise(math.pow, "power")


def power(x, p):
    """``x ** p`` as NumPy's operator computes it for an array ``x`` and a scalar ``p``, on every CPU.

    The operator takes exact shortcuts for ``p`` in {-1, 0, 0.5, 1, 2} (reciprocal, ones,
    square root, copy, square), kept here; any other exponent is ``math.pow`` element by
    element, where NumPy's AVX-512 kernel would differ in the last bit.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim and np.ndim(p) == 0:
        e = float(p)
        shortcut = {2.0: np.square, 0.5: np.sqrt, 1.0: np.positive, -1.0: np.reciprocal, 0.0: np.ones_like}
        if e in shortcut:
            return shortcut[e](x)
    return _pow(x, p)
cbrt = _elementwise(math.cbrt, "cbrt")


def _c_hypot() -> Callable[[float, float], float]:
    # Python's math.hypot is its own algorithm; NumPy's scalar loop calls the C library's
    try:
        fn = ctypes.CDLL(None).hypot
    except (OSError, AttributeError, TypeError):  # no process-wide C library handle (Windows)
        return math.hypot
    fn.restype, fn.argtypes = ctypes.c_double, (ctypes.c_double, ctypes.c_double)
    return fn


hypot = _elementwise(_c_hypot(), "hypot")
