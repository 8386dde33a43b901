"""exp, cos, sin, log and pow elementwise through the C library, so that every CPU gives the same numbers.

numpy chooses its own SIMD code for these functions by CPU when it is imported: on a CPU with AVX-512 it
runs Intel's SVML (within 4 ulp), elsewhere the C library's (within 1 ulp); the two differ in the last
bits. The runs are chaotic in such bits: one ulp up in 30 % of ρ*'s values moves the paper scenario's
greedy V_integral from 4,978.9 to 4,860.1, and one ulp in the SMC's cosines moves its V_integral from
7,240.7 to 7,176.2. Everything that feeds a run's numbers (ρ*, the SMC's basis, the MPC's kernels, the
planned model's log, the ensembles' start draws) calls these instead of numpy's; the deposit kernel
already calls ``math.exp`` in compiled code.

Each is a compiled loop over ``math.exp`` & co., which numba lowers to the C library's function (no
vector library: ``numba.config.USING_SVML`` is off unless Intel's runtime is installed, and
tests/test_libm.py checks every value against CPython's ``math``). They take array_like input and
return a float64 array of its shape (a 0-d array for a scalar).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


def _elementwise(f):
    """A compiled ``kernel(x, out)``: out[i] = f(x[i]) over flat float64 arrays."""
    @njit(cache=True, nogil=True)
    def kernel(x, out):
        for i in range(x.size):
            out[i] = f(x[i])
    return kernel


_exp, _cos, _sin, _log, _lgamma = (_elementwise(f) for f in (math.exp, math.cos, math.sin, math.log, math.lgamma))


@njit(cache=True, nogil=True)
def _pow(x, p, out):
    for i in range(x.size):
        out[i] = math.pow(x[i], p)


def _apply(kernel, x, *args) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    flat = np.ascontiguousarray(a).reshape(-1)
    out = np.empty_like(flat)
    kernel(flat, *args, out)
    return out.reshape(a.shape)


def exp(x) -> np.ndarray:
    """e^x elementwise, the C library's."""
    return _apply(_exp, x)


def cos(x) -> np.ndarray:
    """cos x elementwise (x in radians), the C library's."""
    return _apply(_cos, x)


def sin(x) -> np.ndarray:
    """sin x elementwise (x in radians), the C library's."""
    return _apply(_sin, x)


def log(x) -> np.ndarray:
    """ln x elementwise, the C library's (−inf at 0, NaN below)."""
    return _apply(_log, x)


def lgamma(x) -> np.ndarray:
    """ln |Γ(x)| elementwise, the C library's (numba lowers ``math.lgamma`` to it; CPython's own ``math.lgamma``
    is another implementation and may differ in the last bits)."""
    return _apply(_lgamma, x)


def power(x, p: float) -> np.ndarray:
    """x**p elementwise for one exponent ``p``, the C library's pow."""
    return _apply(_pow, x, float(p))


def gaussian_filter(values, sigma, *, mode: str = "reflect", cval: float = 0.0, truncate: float = 4.0,
                    radius=None) -> np.ndarray:
    """scipy.ndimage.gaussian_filter of order 0, the same arithmetic with the C library's exp in its kernel.

    scipy builds each axis's taps e^{−x²/(2σ²)}, x = −r..r (r = ``radius`` or int(``truncate``·σ + 0.5)),
    with numpy's exp, then normalises them to sum 1 and correlates the axes in turn (``correlate1d``);
    an axis of σ ≤ 1e-15 is left as it is. Here the taps come from :func:`exp`, and the rest is scipy's own
    code in the same order, so on a CPU where numpy's exp is the C library's the two agree to the bit.
    ``sigma`` and ``radius``: one value or one per axis (cells); ``mode`` and ``cval`` as scipy's (its default
    "reflect"). Returns a new float64 array."""
    from scipy.ndimage import correlate1d

    src = np.asarray(values, dtype=np.float64)
    out = np.empty_like(src)
    sigmas = np.broadcast_to(np.asarray(sigma, dtype=float), (src.ndim,))
    radii = (None,) * src.ndim if radius is None else tuple(np.broadcast_to(np.asarray(radius), (src.ndim,)))
    for axis, (s, r) in enumerate(zip(sigmas, radii)):
        s = float(s)
        if not s > 1e-15:
            continue
        lw = int(truncate * s + 0.5) if r is None else int(r)
        x = np.arange(-lw, lw + 1)
        taps = exp(-0.5 / (s * s) * x ** 2)
        taps = taps / taps.sum()
        correlate1d(src, taps[::-1], axis, out, mode, cval, 0)
        src = out
    if src is not out:   # every σ ≤ 1e-15: a copy, as scipy's
        out[...] = src
    return out
