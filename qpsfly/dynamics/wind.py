"""Wind for the simulated vehicle: a steady mean plus first-order (Gauss-Markov) gusts.

Beyond the paper, whose model has no air. The air's velocity is

    w(t) = w_mean + g(t),   g_{n+1} = a g_n + sigma sqrt(1 - a^2) xi_n,   a = exp(-T / tau)

per ENU axis, updated every ``update_period_ns`` (T) of sim time and held in between:
the exact discretisation of an Ornstein-Uhlenbeck process with standard deviation sigma and
correlation time tau, the first-order stand-in for a Dryden spectrum that ArduPilot's
SITL uses too. It acts on the vehicle through the plant's linear drag,
``-c (r' - w)`` (:class:`qpsfly.dynamics.PlantOptions`).

Deterministic: the gusts come from the ``numpy.random.Generator`` passed in, one update per
period of integer-ns sim time, so the same seed gives the same wind whatever the caller's
block size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qpsfly.errors import DynamicsError

__all__ = ["Gusts", "WindModel"]


@dataclass(frozen=True)
class WindModel:
    """Parameters of the wind.

    Attributes
    ----------
    mean_m_s : tuple of 3 floats
        Steady wind, ENU m/s: the velocity of the air (east, north, up), i.e. the
        direction it blows towards.
    gust_std_m_s : float
        Standard deviation of the gusts per axis, m/s (0 = steady wind).
    gust_time_constant_s : float
        Correlation time tau of the gusts, s.
    update_period_ns : int
        Sim time between gust updates, ns.
    """

    mean_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_m_s: float = 0.0
    gust_time_constant_s: float = 2.0
    update_period_ns: int = 20_000_000

    def __post_init__(self) -> None:
        mean = tuple(float(w) for w in np.ravel(self.mean_m_s))
        if len(mean) != 3 or not all(math.isfinite(w) for w in mean):
            raise DynamicsError(f"wind mean_m_s must be 3 finite numbers, got {self.mean_m_s!r}")
        object.__setattr__(self, "mean_m_s", mean)
        if not (math.isfinite(self.gust_std_m_s) and self.gust_std_m_s >= 0):
            raise DynamicsError(f"gust_std_m_s must be >= 0, got {self.gust_std_m_s!r}")
        if not (math.isfinite(self.gust_time_constant_s) and self.gust_time_constant_s > 0):
            raise DynamicsError(
                f"gust_time_constant_s must be > 0, got {self.gust_time_constant_s!r}")
        if int(self.update_period_ns) <= 0:
            raise DynamicsError(f"update_period_ns must be > 0, got {self.update_period_ns!r}")
        object.__setattr__(self, "update_period_ns", int(self.update_period_ns))

    @property
    def is_calm(self) -> bool:
        """No wind at all."""
        return self.gust_std_m_s == 0.0 and not any(self.mean_m_s)

    def to_dict(self) -> dict:
        return {"mean_m_s": list(self.mean_m_s), "gust_std_m_s": self.gust_std_m_s,
                "gust_time_constant_s": self.gust_time_constant_s,
                "update_period_ns": self.update_period_ns}


class Gusts:
    """The wind's time history for one flight (stateful; advance with :meth:`at`).

    Parameters
    ----------
    model : WindModel
    rng : numpy.random.Generator
        Source of the gusts (seeded by the caller).
    t0_ns : int
        Sim time of the first update.
    """

    def __init__(self, model: WindModel, rng: np.random.Generator, t0_ns: int = 0):
        self.model = model
        self._rng = rng
        self._mean = np.asarray(model.mean_m_s, dtype=float)
        period_s = model.update_period_ns * 1e-9
        self._a = math.exp(-period_s / model.gust_time_constant_s)
        self._b = model.gust_std_m_s * math.sqrt(1.0 - self._a * self._a)
        # start in the stationary distribution, not at zero gust
        self._gust = (rng.standard_normal(3) * model.gust_std_m_s
                      if model.gust_std_m_s > 0 else np.zeros(3))
        self._t_ns = int(t0_ns)  # time of the current value

    @property
    def t_ns(self) -> int:
        """Sim time of the wind value :meth:`at` returns for now."""
        return self._t_ns

    def at(self, t_ns: int) -> np.ndarray:
        """The air's velocity (3,), ENU m/s, held since the last update at or before t_ns.

        Time only moves forward: an earlier ``t_ns`` returns the current value.
        """
        period = self.model.update_period_ns
        n = (int(t_ns) - self._t_ns) // period
        if n > 0 and self._b > 0:
            for _ in range(n):
                self._gust = self._a * self._gust + self._b * self._rng.standard_normal(3)
        if n > 0:
            self._t_ns += n * period
        return self._mean + self._gust
