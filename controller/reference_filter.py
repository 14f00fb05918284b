"""The reference filter of eq. (48), discretised exactly.

The compensator is fed by the reference filtered through the desired closed-loop
dynamics: ``q_df'' + a1 q_df' + a0 q_df = a0 q_d + a1 q_d'`` (with ``q_d'`` the
reference's piecewise velocity: a step contributes no impulse). Over one sample the
right-hand side of a piecewise-linear reference is affine in time, so with the state
``z = [q_df, q_df']`` the update

    z[k+1] = Phi z[k] + Gamma0 f0 + Gamma1 f1,   f(tau) = f0 + f1 tau

is exact (Van Loan's block matrix exponential; a first-order hold, not forward Euler).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

__all__ = ["ReferenceFilter", "discretise"]


def discretise(a1: float, a0: float, Ts: float) -> tuple[float, ...]:
    """The exact one-sample update of the filter with poles ``(a1, a0)``.

    Returns ``(p00, p01, p10, p11, g00, g10, g01, g11)``: ``Phi`` row by row, then the
    columns ``Gamma0`` and ``Gamma1`` (the order :meth:`ReferenceFilter.advance` unpacks).
    """
    block = np.zeros((4, 4))
    block[0, 1] = 1.0
    block[1, 0] = -a0
    block[1, 1] = -a1
    block[1, 2] = 1.0  # f enters the acceleration
    block[2, 3] = 1.0  # f' = f1, constant over the sample
    exp = expm(block * Ts)
    phi = exp[:2, :2]
    gamma0 = exp[:2, 2]
    gamma1 = exp[:2, 3]
    return (
        float(phi[0, 0]), float(phi[0, 1]), float(phi[1, 0]), float(phi[1, 1]),
        float(gamma0[0]), float(gamma0[1]), float(gamma1[0]), float(gamma1[1]),
    )


class ReferenceFilter:
    """``(a0 + a1 s) / (s^2 + a1 s + a0)`` applied to a sampled piecewise-linear reference.

    ``output`` / ``velocity`` are ``q_df[k]`` and ``q_df'[k]``; :meth:`advance` moves the
    state one sample on, given the raw reference and its slope at sample ``k``.
    Changing the poles with :meth:`set_poles` keeps the state: no jump.
    """

    __slots__ = ("output", "velocity", "_a1", "_a0", "_Ts", "_c")

    def __init__(self, *, a1: float, a0: float, Ts: float, reference: float = 0.0, slope: float = 0.0) -> None:
        self._Ts = Ts
        self.output = reference
        self.velocity = slope
        self._a1 = a1
        self._a0 = a0
        self._c = discretise(a1, a0, Ts)

    def set_poles(self, *, a1: float, a0: float) -> None:
        if (a1, a0) != (self._a1, self._a0):
            self._a1, self._a0 = a1, a0
            self._c = discretise(a1, a0, self._Ts)

    def reset(self, reference: float, slope: float) -> None:
        """Put the filter at rest on the reference (its steady state for a ramp)."""
        self.output = reference
        self.velocity = slope

    def advance(self, reference: float, slope: float) -> None:
        """One sample on, with the reference ``reference + slope*tau`` over the sample."""
        p00, p01, p10, p11, g00, g10, g01, g11 = self._c
        f0 = self._a0 * reference + self._a1 * slope
        f1 = self._a0 * slope
        y = self.output
        v = self.velocity
        self.output = p00 * y + p01 * v + g00 * f0 + g01 * f1
        self.velocity = p10 * y + p11 * v + g10 * f0 + g11 * f1
