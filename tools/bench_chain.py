#!/usr/bin/env python3
"""Full-stop chains flown as one flight: how often a chain of legs, each valid from rest,
breaks a limit as flown, and what the chain test costs.

Algorithm 2 times each sigma_3 leg from rest; ``temporal.certify_chain`` then flies the
timed chain as the vehicle does (each leg straight after the one before, knots on the ns
clock) and stretches a leg that fails. This draws seeded random three-leg chains (legs of
the campus's order: about 15 m across, 4 m up or down, the paper's vehicle, s_max 400
rad/s, delta 0.35 m), times them with ``time_legs`` and certifies them, and prints how many
needed a stretch (with the first violation of the chain as timed), the stretch they got,
and the wall time of the timing against the chain test.

    python tools/bench_chain.py [--chains 1500] [--seed 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from qpsfly.dynamics import QPSParams
from qpsfly.planning.temporal import TimingSettings, certify_chain, time_legs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chains", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=2)
    args = ap.parse_args()
    settings = TimingSettings(params=QPSParams.compose(), rotor_speed_max_rad_s=400.0,
                              tracking_error_max_m=0.35)
    rng = np.random.default_rng(args.seed)
    time_legs(settings, [[0, 0, 50], [5, 0, 50]], workers=1)  # compile outside the timing
    timing_s = chain_s = 0.0
    stretched = 0
    for k in range(args.chains):
        steps = rng.normal(size=(3, 3)) * [15.0, 15.0, 4.0]
        pts = np.vstack([[0.0, 0.0, 50.0], np.cumsum(steps, axis=0) + [0.0, 0.0, 50.0]])
        t0 = time.perf_counter()
        legs = time_legs(settings, pts, workers=1)
        t1 = time.perf_counter()
        cert = certify_chain(settings, pts, [leg.duration_s for leg in legs])
        t2 = time.perf_counter()
        timing_s += t1 - t0
        chain_s += t2 - t1
        if any(cert.stretches):
            stretched += 1
            before = [round(leg.duration_s, 3) for leg in legs]
            after = [round(d, 3) for d in cert.durations_s]
            print(f"chain {k}: {pts.round(2).tolist()}\n  timed {before} s -> flown "
                  f"{after} s (stretches {list(cert.stretches)})")
    print(f"{stretched} of {args.chains} chains needed a stretch "
          f"({100.0 * stretched / args.chains:.2f} %)")
    print(f"wall time: Algorithm 2 {timing_s:.2f} s, chain test {chain_s:.2f} s "
          f"(ratio {chain_s / timing_s:.3f})")


if __name__ == "__main__":
    main()
