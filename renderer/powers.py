"""Whole-number powers by squaring, for the kernels' hot exponents.

``pow`` is a libm call, slow beside a few multiplications.  Two exponents the kernels raise to at every light sample or march
step are usually whole numbers: a Phong shininess (20, 50, 200) and the march's alpha law at a step that
is a multiple of the seed's 0.01 (the 4x coarser shadow step gives 4).  `pow_whole` multiplies those out in
log2(n) squarings; `whole_exponent` says once per hit or ray whether an exponent qualifies, and
`power` takes that answer and picks the squaring or ``pow``.  The result
agrees with ``pow`` to about n ulps (each squaring doubles the relative error it inherits): 4e-15 at a
shininess of 20, 2e-13 at 1024, far below what a float32 film holds.
"""

from __future__ import annotations

import math

from .jit import njit

MAX_WHOLE_EXPONENT = 1024  # 10 squarings at most; larger exponents keep pow


@njit(cache=True, inline="always")
def whole_exponent(e):
    # returns int(e) when e is a whole number in [1, MAX_WHOLE_EXPONENT], else 0 (use pow)
    if 1.0 <= e <= MAX_WHOLE_EXPONENT and e == math.floor(e):
        return int(e)
    return 0


@njit(cache=True, inline="always")
def pow_whole(s, n):
    # returns s ** n for an integer n >= 1 by squaring
    r = 1.0
    while n:
        if n & 1:
            r *= s
        s *= s
        n >>= 1
    return r


@njit(cache=True, inline="always")
def power(s, e, n):
    # returns s ** e: by squaring when n = whole_exponent(e) (hoisted by the caller) is not 0, else by pow;
    # for e = 1 that is s exactly
    return pow_whole(s, n) if n else s ** e
