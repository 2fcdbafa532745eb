"""float32 tolerances derived from the computation, not read off one machine's output.

A float32 rounding moves a value by at most ``EPS / 2`` of its size (``EPS = 2**-23``). Two
evaluations of one function that differ only in the order of their sums (another batch shape,
padded slots, permuted parts, jit or not, another CPU's kernels) differ by the roundings
accumulated along the computation, each relative to the size of the quantities involved. A sum
of ``width`` terms accumulates about ``sqrt(width)`` roundings when the errors are independent
and ``width`` in the worst case; ``depth`` layers add up. :func:`reorder_atol` takes the worst
case, ``depth * width`` roundings of the output's ``scale``, which is still far below what a bug
(a wrong pose, a padded part leaking in) changes: 1e-3 and up. Steps that amplify earlier errors
multiply it by their ``conditioning``: an SVD or Gram-Schmidt by about the inverse relative gap
of the singular values it separates (an ill-conditioned frame turns a 1e-7 input change into a
1e-7 / gap output change).
"""
from __future__ import annotations

import numpy as np

EPS = float(np.finfo(np.float32).eps)  # 1.19e-7


def reorder_atol(scale: float = 1.0, depth: int = 1, width: int = 1, conditioning: float = 1.0) -> float:
    """Absolute tolerance for two float32 evaluations of one computation in another order."""
    return EPS * float(scale) * max(depth, 1) * max(width, 1) * max(conditioning, 1.0)


def scale_of(*arrays) -> float:
    """The size of a quantity: its largest absolute entry (at least 1e-3, so a quantity that is
    all near zero is not compared to a tolerance far below its own rounding noise)."""
    return max(1e-3, max(float(np.max(np.abs(np.asarray(a)))) for a in arrays))
