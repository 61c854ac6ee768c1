"""Elementary functions that give the same bits on every x86-64 CPU, for the dataset build.

NumPy dispatches its float64 ``power``, ``sin``, ``cos``, ``arctan2``, ``exp``, ``log``… to
vectorised kernels chosen by the CPU at run time: with AVX-512 they come from other code than
on an AVX2 CPU, and differ in the last bit. A build that feeds such a value into geometry
(a bowl profile's ``s ** p``, a bolt circle's ``cos``) then writes other digits, so the same
recipe and package versions gave Kitchen two content hashes on two machines. These functions
evaluate the C library's scalar functions element by element (what NumPy itself does on CPUs
without those kernels), so a build is the same on either; they are meant for the small arrays of
shape generation and pose computation, not for per-step numerics.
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
power = _elementwise(math.pow, "power")
cbrt = _elementwise(math.cbrt, "cbrt")


def _c_hypot() -> Callable[[float, float], float]:
    # Python's math.hypot is its own algorithm; NumPy's scalar loop calls the C library's
    fn = ctypes.CDLL(None).hypot
    fn.restype, fn.argtypes = ctypes.c_double, (ctypes.c_double, ctypes.c_double)
    return fn


hypot = _elementwise(_c_hypot(), "hypot")
