"""Algorithm 1 for many loops at once: the vectorised twin of :class:`~controller.Compensator`.

:class:`CompensatorBatch` holds ``V`` controllers that share a sample period and a
reference; every other setting (scheme, gains, poles, P, lambda, epsilon, saturation,
kc_hat0, filtering) is one vector entry per loop. :meth:`CompensatorBatch.step` is
:meth:`Compensator.step` written with numpy over the loops, with the same operations in
the same order: numpy's ``+ - * /`` round like Python's floats, so given the same
measurements both give the same floats bit for bit. The gains and poles come from
:class:`~controller.CompensatorConfig`, the filter's exact update from
:func:`~controller.reference_filter.discretise`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from afcbench.reference import Reference
from controller.compensator import CompensatorConfig, Scheme
from controller.reference_filter import discretise

__all__ = ["CompensatorBatch"]

_Vector = np.ndarray


def _column(values: Sequence[float | None], *, missing: float = 0.0) -> _Vector:
    return np.array([missing if v is None else float(v) for v in values], dtype=float)


class CompensatorBatch:
    """``V`` loops' controllers: nominal PD plus each loop's friction compensation.

    After each :meth:`step` the attributes ``reference`` (a float: the loops share it),
    ``reference_filtered``, ``error``, ``u_nominal``, ``compensation``, ``u``, ``kc_hat``
    and ``sigma`` (vectors) describe that sample, like the scalar controller's.
    """

    def __init__(self, configs: Sequence[CompensatorConfig], *, reference: Reference) -> None:
        if not configs:
            raise ValueError("a CompensatorBatch needs at least one configuration")
        Ts = configs[0].Ts
        if any(c.Ts != Ts for c in configs):
            raise ValueError("the loops of a CompensatorBatch must share Ts")
        self.configs = tuple(configs)
        self.size = len(configs)
        self._reference = reference
        self._Ts = Ts
        self._half_Ts = 0.5 * Ts
        gains = np.array([c.gains for c in configs], dtype=float)
        self._kp, self._kd, self._ki = (np.ascontiguousarray(g) for g in gains.T)
        self._P = _column([c.P for c in configs])
        self._lambda = _column([c.lambda_ for c in configs])
        self._epsilon = _column([c.epsilon for c in configs])
        self._neg_epsilon = -self._epsilon
        self._viscous = _column([c.viscous for c in configs])
        self._limit = _column([c.u_limit for c in configs], missing=np.inf)
        self._saturated = bool(np.isfinite(self._limit).any())
        self._neg_limit = -self._limit

        schemes = [c.scheme for c in configs]
        self._sigma1 = np.array([s is Scheme.ADAPTIVE for s in schemes])
        estimating = np.array([s in (Scheme.ADAPTIVE, Scheme.SGN) for s in schemes])
        self._integral_mask = np.array([s is Scheme.INTEGRAL for s in schemes])
        self._any_estimating = bool(estimating.any())
        self._any_sigma1 = bool(self._sigma1.any())
        self._all_sigma1 = bool(self._sigma1.all())
        self._estimating = None if estimating.all() else estimating.astype(float)
        self._any_integral = bool(self._integral_mask.any())
        self._all_integral = bool(self._integral_mask.all())

        # The reference filter of eq. (48): its state is a (2, V) array, rows q_df, q_df'.
        filtered = np.array([c.filter_reference for c in configs])
        self._any_filtered = bool(filtered.any())
        self._filtered = None if filtered.all() else filtered
        poles = [c.poles for c in configs]
        exact = {p: discretise(p[0], p[1], Ts) for p in set(poles)}
        coefficients = np.array([exact[p] for p in poles], dtype=float)
        self._a1 = _column([p[0] for p in poles])
        self._a0 = _column([p[1] for p in poles])
        c = coefficients.T
        self._phi_output = np.stack([c[0], c[2]])    # p00, p10: what q_df feeds
        self._phi_velocity = np.stack([c[1], c[3]])  # p01, p11: what q_df' feeds
        self._gamma0 = np.stack([c[4], c[5]])        # g00, g10
        self._gamma1 = np.stack([c[6], c[7]])        # g01, g11
        r0, dr0 = reference.at(reference.start)
        self._state = np.stack([np.full(self.size, r0), np.full(self.size, dr0)])
        self._forcing_key: tuple[float, float] | None = None
        self._forcing = (np.zeros(self.size), np.zeros(self.size))
        self._viscous_key: float | None = None
        self._viscous_term = np.zeros(self.size)
        self._started = False

        zeros = self._zeros = np.zeros(self.size)  # shared, never written in place
        self.kc_hat = _column([c.kc_hat0 for c in configs])
        self._kc_hat_rate = zeros
        self._integral = zeros
        self._error_previous = zeros
        self.t = 0.0
        self.reference = r0
        self.reference_filtered: _Vector | float = r0
        self.error = zeros
        self.u_nominal = zeros
        self.compensation = zeros
        self.u = zeros
        self.sigma = zeros

    def _filter(self, r: float, dr: float) -> tuple[_Vector | float, _Vector | float]:
        """``(q_df[k], q_df'[k])`` and the filter one sample on (ReferenceFilter.advance)."""
        if not self._any_filtered:
            return r, dr
        state = self._state
        if not self._started:
            state = np.stack([np.full(self.size, r), np.full(self.size, dr)])
        if self._forcing_key != (r, dr):
            self._forcing_key = (r, dr)
            self._forcing = (self._a0 * r + self._a1 * dr, self._a0 * dr)
        f0, f1 = self._forcing
        output, velocity = state[0], state[1]
        self._state = self._phi_output * output + self._phi_velocity * velocity + self._gamma0 * f0 + self._gamma1 * f1
        if self._filtered is not None:
            return np.where(self._filtered, output, r), np.where(self._filtered, velocity, dr)
        return output, velocity

    def step(self, t: float, position: _Vector, velocity: _Vector) -> _Vector:
        """Algorithm 1 at sample time ``t`` for every loop; returns the total inputs (saturated)."""
        r, dr = self._reference.at(t)
        rf, drf = self._filter(r, dr)
        self._started = True
        e = r - position
        if self._viscous_key != dr:
            self._viscous_key = dr
            self._viscous_term = self._viscous * dr
        u_nom = self._kp * e + self._kd * (dr - velocity) + self._viscous_term
        w: _Vector | float = 0.0
        sigma: _Vector | float = 0.0
        if self._any_estimating:
            w, sigma = self._adapt(r, dr, rf, drf, position, velocity, u_nom)
        if self._any_integral:
            w = self._integrate(e, u_nom, w)
        self._error_previous = e
        u = u_nom + w
        if self._saturated:
            u = np.minimum(np.maximum(u, self._neg_limit), self._limit)
        self.t = t
        self.reference = r
        self.reference_filtered = rf
        self.error = e
        self.u_nominal = u_nom
        self.compensation = w if isinstance(w, np.ndarray) else self._zeros
        self.sigma = sigma if isinstance(sigma, np.ndarray) else self._zeros
        self.u = u
        return u

    def _adapt(
        self, r: float, dr: float, rf: _Vector | float, drf: _Vector | float,
        position: _Vector, velocity: _Vector, u_nom: _Vector,
    ) -> tuple[_Vector, _Vector]:
        """sigma1 / sgn, the dead zone, the trapezoidal update of kc_hat >= 0 and w."""
        if self._any_sigma1:
            # sigma1 (eq. 8): sgn(velocity), or at rest sgn(u_nom); v + 0*u_nom is v exactly.
            at_rest = velocity == 0.0
            pushed = u_nom * (at_rest if self._all_sigma1 else at_rest & self._sigma1)
            sigma = np.sign(velocity + pushed)
        else:
            sigma = np.sign(velocity)
        if self._estimating is not None:
            sigma = sigma * self._estimating  # none / integral loops: no estimate, no w
        ef = rf - position
        if dr == 0.0:  # the dead zone: no adaptation and no compensation while |e_f| < epsilon
            live = (ef <= self._neg_epsilon) | (ef >= self._epsilon)
            sigma = sigma * live
        rate = self._P * sigma * ((drf - velocity) + self._lambda * ef)
        kc_hat = self.kc_hat + self._half_Ts * (self._kc_hat_rate + rate)
        self.kc_hat = np.maximum(kc_hat, 0.0)
        self._kc_hat_rate = rate
        return self.kc_hat * sigma, sigma

    def _integrate(self, e: _Vector, u_nom: _Vector, w: _Vector | float) -> _Vector:
        """PD plus integral action with conditional integration as anti-windup."""
        u_unsat = u_nom + self._ki * self._integral
        winding = (np.abs(u_unsat) >= self._limit) & (u_unsat * e > 0.0)
        step = self._integral + self._half_Ts * (self._error_previous + e)
        self._integral = np.where(winding, self._integral, step)
        w_integral = self._ki * self._integral
        if self._all_integral:
            return w_integral
        return np.where(self._integral_mask, w_integral, w)
