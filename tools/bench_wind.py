"""How much wind the campus plan survives: the paper's controller against the disturbance
observer (beyond the paper; the paper's model has no air).

For three controllers (the paper's law v = K(z_d - z), the default snap feed-forward, and
snap feed-forward with the disturbance observer at 8 rad/s) and a crosswind of 0..10 m/s
with a linear body drag C = 0.3 N s/m: plans the campus mission with test(T) flying in the
drag and the steady wind (the mission's ``[environment]``), then flies the whole plan with
the dynamics core in 20 ms blocks, as the SITL steps it, adding seeded Gauss-Markov gusts
(sigma = 20 % of the wind, tau = 2 s); a fourth configuration plans with 0.1 m of delta
held in reserve for those gusts. Prints the plan's time, the flight's maximum
tracking error and rotor speed against delta and s_max, and for each controller the
strongest wind it was planned for and flew within both bounds. Benchmarks measure; nothing
here gates CI.

    python tools/bench_wind.py [MISSION.toml] [--seed N] [--winds 0,2,4,...]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DRAG_N_S_M = 0.3
GUST_FRACTION = 0.2
OBSERVER_RAD_S = 8.0
RESERVE_M = 0.1  # of delta, left by test(T) for the gusts it does not simulate
BLOCK_STEPS = 20  # 20 ms at 1 kHz, the SITL's chunk


def fly(plan, params, *, law, observer, wind_m_s, seed, rate_hz, delta_m):
    """(max tracking error m, max rotor speed rad/s, status) of the whole plan in the wind."""
    from qpsfly.dynamics import (
        ControlLaw,
        PlantOptions,
        SafetyLimits,
        Simulator,
        VehicleState,
    )
    from qpsfly.dynamics.wind import Gusts, WindModel

    traj = plan.reference()  # sigma_3 legs, or the non-stop curve the planner certified
    sim = Simulator(
        params, rate_hz=rate_hz, law=ControlLaw(law),
        plant=PlantOptions(linear_drag_n_s_m=DRAG_N_S_M),
        limits=SafetyLimits(params.rotor_speed_max_rad_s, delta_m),
        initial_state=VehicleState.at_rest(plan.positions_enu[0], params, hovering=True),
        armed=True, disturbance_observer_rad_s=observer,
    )
    sim.set_reference(traj)
    speed = float(np.linalg.norm(wind_m_s))
    gusts = Gusts(WindModel(tuple(wind_m_s), GUST_FRACTION * speed, 2.0),
                  np.random.default_rng(seed))
    n_blocks = int(np.ceil((plan.total_time_s + 3.0) * rate_hz / BLOCK_STEPS))
    max_err = max_rotor = 0.0
    status = "COMPLETED"
    for _ in range(n_blocks):
        sim.set_wind(gusts.at(sim.t_ns))
        block = sim.advance(BLOCK_STEPS, record_stride=BLOCK_STEPS)
        max_err = max(max_err, block.max_tracking_error_m)
        max_rotor = max(max_rotor, block.max_rotor_speed_rad_s)
        if block.status.name != "COMPLETED":
            status = block.status.name
            break
    return max_err, max_rotor, status


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mission", nargs="?", default=str(REPO / "missions" / "ua_campus.toml"))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--winds", default="0,2,4,6,8,10", help="crosswinds, m/s")
    args = ap.parse_args(argv)

    import dataclasses

    from qpsfly.app.pipeline import plan_mission
    from qpsfly.errors import PlanningError
    from qpsfly.mission import EnvironmentSpec, load_mission

    base = load_mission(args.mission)
    # across the straight line start -> goal: the worst direction for a lateral bound
    track = base.goal_enu - base.start_enu
    across = np.array([-track[1], track[0], 0.0]) / np.linalg.norm(track[:2])
    delta, smax = base.safety.delta_m, base.safety.rotor_speed_max_rad_s
    observed = f"snap ff + observer {OBSERVER_RAD_S:g}"
    controllers = [("paper law", "paper", 0.0, 0.0),
                   ("snap feed-forward", "snap_feedforward", 0.0, 0.0),
                   (observed, "snap_feedforward", OBSERVER_RAD_S, 0.0),
                   (f"{observed}, reserve {RESERVE_M:g} m", "snap_feedforward", OBSERVER_RAD_S,
                    RESERVE_M)]
    winds = [float(w) for w in args.winds.split(",")]
    print(f"campus mission; crosswind along ENU ({across[0]:+.2f}, {across[1]:+.2f}, 0); "
          f"drag {DRAG_N_S_M} N s/m; test(T) in the steady wind, flight adds gusts "
          f"(sigma {GUST_FRACTION:.0%} of the wind, tau 2 s, seed {args.seed}); bounds: "
          f"delta {delta} m, s_max {smax:g} rad/s")
    print(f"{'controller':<34} {'wind':>5} {'plan s':>7} {'legs':>4} {'max err m':>9} "
          f"{'max rotor':>9}  ok")
    best: dict[str, tuple[float, float] | None] = {}
    calm: dict[str, float] = {}  # plan time in drag without wind
    for name, law, observer, reserve in controllers:
        best[name] = None
        for w in winds:
            wind = tuple(float(c) for c in w * across)
            mission = dataclasses.replace(
                base,
                timing=dataclasses.replace(base.timing, control_law=law,
                                           disturbance_observer_rad_s=observer,
                                           tracking_reserve_m=reserve),
                environment=EnvironmentSpec(wind_m_s=wind, gust_std_m_s=GUST_FRACTION * w,
                                            drag_n_s_m=DRAG_N_S_M))
            t = time.perf_counter()
            try:
                plan = plan_mission(mission)
            except PlanningError as exc:
                print(f"{name:<34} {w:5.1f}  no plan: {str(exc)[:90]}")
                continue
            err, rotor, status = fly(plan, mission.qps, law=law, observer=observer,
                                     wind_m_s=np.array(wind), seed=args.seed,
                                     rate_hz=mission.timing.rate_hz, delta_m=delta)
            ok = status == "COMPLETED" and err <= delta and rotor <= smax
            if w == 0.0:
                calm[name] = plan.total_time_s
            if ok and (best[name] is None or w > best[name][0]):
                best[name] = (w, plan.total_time_s)
            print(f"{name:<34} {w:5.1f} {plan.total_time_s:7.1f} {plan.n_waypoints - 1:4d} "
                  f"{err:9.3f} {rotor:9.1f}  {'yes' if ok else 'NO'}"
                  f"{'' if status == 'COMPLETED' else ' ' + status}"
                  f"   ({time.perf_counter() - t:.1f} s)")
    print()
    for name, b in best.items():
        shown = "none" if b is None else f"{b[0]:g} m/s (plan {b[1]:.1f} s)"
        print(f"STRONGEST CROSSWIND FLOWN WITHIN BOUNDS, {name}: {shown}")
    if "paper law" in calm and observed in calm:
        print(f"RATIO of planned mission time in drag, no wind, paper law / observer: "
              f"{calm['paper law'] / calm[observed]:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
