#!/usr/bin/env python3
"""The tilt need in drag: the compiled kernel against scipy.optimize.newton, vectorised.

The non-stop allocation's stage 2 asks, for every sample of every segment, the smallest
time scale at which the tilt limit holds for the thrust that also overcomes the drag
(:func:`qpsfly.dynamics.time_allocation._tilt_need_in_drag`); SLSQP's finite differences
evaluate it about 7,500 times on the campus plan, on ~3,400 samples each. This prints the
wall time per evaluation of the compiled safeguarded Newton (what the planner uses) and of
``scipy.optimize.newton`` with an array start (the library's vectorised Newton, on the same
margin and derivative), their ratio, how many samples scipy left unconverged, and the
largest relative difference where both converged. Random samples (seeded), speeds and
accelerations of the campus's order, the shipped missions' drag on the 0.8 kg vehicle.

    python tools/bench_tilt_need.py [--samples 3430] [--repeat 50]
"""

from __future__ import annotations

import argparse
import math
import time
import warnings

import numpy as np
from scipy.optimize import newton

from qpsfly.dynamics.limits import AirDrag
from qpsfly.dynamics.time_allocation import _tilt_need_in_drag

TAN_MAX = math.tan(math.radians(35.0))
G = 9.81


def scipy_need(v: np.ndarray, a: np.ndarray, drag: AirDrag) -> np.ndarray:
    """The same margin, ``tan (g alpha^2 + f_U) - |f_h|``, by scipy's vectorised Newton."""
    q = drag.quadratic_per_m * np.linalg.norm(v, axis=1)
    big_a, big_b = a + q[:, None] * v, drag.linear_per_s * v

    def margin(al):
        fx, fy = big_a[:, 0] + al * big_b[:, 0], big_a[:, 1] + al * big_b[:, 1]
        return TAN_MAX * (G * al * al + big_a[:, 2] + al * big_b[:, 2]) - np.hypot(fx, fy)

    def slope(al):
        fx, fy = big_a[:, 0] + al * big_b[:, 0], big_a[:, 1] + al * big_b[:, 1]
        return (TAN_MAX * (2.0 * G * al + big_b[:, 2])
                - (fx * big_b[:, 0] + fy * big_b[:, 1]) / np.hypot(fx, fy))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return newton(margin, np.full(len(v), 3.0), fprime=slope, maxiter=50, tol=1e-10)


def _time(fn, repeat: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=3430, help="70 segments x 49 samples")
    ap.add_argument("--repeat", type=int, default=50)
    args = ap.parse_args()
    rng = np.random.default_rng(1)
    v = rng.normal(size=(args.samples, 3)) * [8.0, 8.0, 2.0]
    a = rng.normal(size=(args.samples, 3)) * 3.0
    drag = AirDrag.of_plant(0.08, 0.018, 0.8)
    ours = _tilt_need_in_drag(v, a, TAN_MAX, G, drag)
    theirs = scipy_need(v, a, drag)
    t_ours = _time(lambda: _tilt_need_in_drag(v, a, TAN_MAX, G, drag), args.repeat)
    t_scipy = _time(lambda: scipy_need(v, a, drag), args.repeat)
    moving = ours > 1e-2
    converged = np.isfinite(theirs) & (np.abs(theirs - ours) < 0.01 * np.maximum(ours, 1e-9))
    both = moving & converged
    print(f"{args.samples} samples: compiled {t_ours * 1e3:.2f} ms, scipy.optimize.newton "
          f"{t_scipy * 1e3:.2f} ms per evaluation -> ratio {t_scipy / t_ours:.1f}x")
    print(f"  scipy off the answer by > 1 % (unconverged or another root): "
          f"{int(np.sum(moving & ~converged))} of {int(moving.sum())} samples; largest "
          f"relative difference elsewhere {np.max(np.abs(theirs - ours)[both] / ours[both]):.2g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
