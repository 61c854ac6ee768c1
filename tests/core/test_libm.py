"""Build numerics that give the same bits on every CPU (packbench._libm)."""

import hashlib
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from packbench import _libm as libm


def test_libm__elementwise_c_library_values_broadcast_and_scalars():
    x = np.linspace(0.05, 3.0, 7)
    assert np.array_equal(libm.power(x, 1.7), np.array([math.pow(v, 1.7) for v in x]))
    assert np.array_equal(libm.arctan2(x[:, None], x[None, :]),
                          np.array([[math.atan2(a, b) for b in x] for a in x]))
    assert libm.power(x, 2.0).shape == (7,) and libm.cos(np.zeros((2, 3))).shape == (2, 3)
    assert isinstance(libm.exp(1.0), float) and libm.exp(1.0) == math.exp(1.0)
    assert libm.hypot(3.0, 4.0) == 5.0 and libm.cbrt(27.0) == math.cbrt(27.0)


_NUMPY_VS_LIBM = """
import numpy as np
from packbench import _libm as L
rng = np.random.default_rng(0)
x, y = rng.uniform(-10, 10, 50000), rng.uniform(-10, 10, 50000)
u, p = rng.uniform(0, 1, 50000), rng.uniform(0.3, 4, 50000)
pairs = [(np.power, L.power, (u, p)), (lambda b: b**2.0, lambda b: L.power(b, 2.0), (u,)),
         (np.arctan2, L.arctan2, (x, y)), (np.exp, L.exp, (x,)), (np.log, L.log, (u,)),
         (np.arccos, L.arccos, (2 * u - 1,)), (np.sin, L.sin, (x,)), (np.cos, L.cos, (x,)), (np.cbrt, L.cbrt, (x,)),
         (np.hypot, L.hypot, (x, y))]
print(sum(int((a(*args) != b(*args)).sum()) for a, b, args in pairs))
"""


def test_libm__equals_numpy_without_its_avx512_kernels():
    # what NumPy computes on a CPU without AVX-512 (its scalar loops call the C library), so a
    # build made on such a CPU and one made here agree; AVX-512 kernels differ in the last bit
    found = set(np.__config__.CONFIG["SIMD Extensions"]["found"])
    off = " ".join(f for f in ("X86_V4", "AVX512_ICL", "AVX512_SPR", "AVX512F", "AVX512_SKX") if f in found)
    env = {**os.environ, **({"NPY_DISABLE_CPU_FEATURES": off} if off else {})}
    r = subprocess.run([sys.executable, "-c", _NUMPY_VS_LIBM], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "0"


def test_kitchen_bowls__same_mesh_bits_on_every_cpu():
    # bowl_010 of the Kitchen recipe's draw: its profile's powers, computed with NumPy's AVX-512
    # kernels, gave another mesh and another dataset content hash on such a CPU
    from packbench.build.procedural_kitchen import bowls

    bowl = bowls(11, np.random.default_rng(0))[10]
    assert bowl.name == "bowl_010"
    assert hashlib.sha256(np.ascontiguousarray(bowl.vertices, np.float64).tobytes()).hexdigest()[:12] == "9ad7f6eefd51"


@pytest.mark.parametrize("name", ["sin", "arctan2"])
def test_libm__names_and_docs(name):
    fn = getattr(libm, name)
    assert fn.__name__ == name and f"numpy.{name}" in fn.__doc__


@pytest.mark.parametrize("p", [2.0, 0.5, 1.0, -1.0, 0.0])
def test_libm_power__keeps_the_exact_shortcuts_of_numpys_operator(p):
    # x ** 2 is a square and x ** 0.5 a square root on every CPU; math.pow differs from both
    x = np.random.default_rng(1).uniform(0.01, 5.0, 20000)
    assert np.array_equal(libm.power(x, p), x**p)
