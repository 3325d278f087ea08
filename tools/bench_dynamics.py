"""Benchmark of the dynamics core.

Prints
  * the real-time factor of the full loop (reference + FL controller + RK4 plant + monitor)
    at 1 kHz on the paper's 150.4 s Table 3 mission (local ENU), recording every step and
    every 100th step;
  * the SITL-style stepping rate (Simulator.advance in 20 ms blocks);
  * the simulate() call overhead on a short 2 s leg (the planner calls it thousands of times);
  * RotorPy (if it imports) simulating the same trajectory for the same duration at the
    same rate with its own SE3 controller and QPS parameters, and the ratio.

Usage: python tools/bench_dynamics.py [--repeats N] [--rotorpy-seconds S | --no-rotorpy]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from qpsfly.dynamics import (
    PiecewisePolynomial,
    QPSParams,
    SafetyLimits,
    Simulator,
    VehicleState,
    simulate,
)

#: Paper Table 3: utm x, utm y, AMSL (local ENU with origin (32.2333, -110.9504, 0)) and t_n.
TABLE3_WAYPOINTS_M = np.array(
    [
        [-368, -162, 753],
        [-348, -143, 756],
        [-347, -142, 757],
        [-346, -141, 758],
        [-345, -140, 759],
        [-234, -29, 759],
        [-233, -28, 760],
        [-166, 39, 762],
        [-103, 102, 762],
        [166, 527, 758],
    ],
    dtype=float,
)
TABLE3_TIMES_S = np.array([0.0, 9.6, 13.0, 16.3, 23.1, 48.7, 52.0, 69.6, 88.0, 150.4])
RATE_HZ = 1000.0


def best_of(repeats: int, fn):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def bench_full_loop(params: QPSParams, traj: PiecewisePolynomial, repeats: int) -> float:
    duration = traj.t_end_s - traj.t_start_s
    limits = SafetyLimits(params.rotor_speed_max_rad_s, tracking_error_max_m=0.35)
    t0 = time.perf_counter()
    simulate(params, traj, t_end_s=0.01)
    print(f"first call (numba JIT or cache load): {time.perf_counter() - t0:.2f} s")
    wall = {}
    for stride in (1, 100):
        wall[stride], result = best_of(
            repeats, lambda s=stride: simulate(params, traj, limits=limits, record_stride=s)
        )
        print(
            f"full loop, 1 kHz, {duration:.1f} s mission, record_stride={stride:>3}: "
            f"{wall[stride] * 1e3:8.1f} ms wall = {duration / wall[stride]:7.0f}x real time "
            f"({wall[stride] / result.n_steps * 1e9:.0f} ns/step; status {result.status.name}, "
            f"max rotor {result.max_rotor_speed_rad_s:.1f} rad/s, "
            f"max error {result.max_tracking_error_m * 100:.2f} cm)"
        )
    return wall[1]


def bench_simulator(params: QPSParams, traj: PiecewisePolynomial, repeats: int) -> None:
    duration = traj.t_end_s - traj.t_start_s
    block = 20

    def run():
        sim = Simulator(
            params, initial_state=VehicleState.at_rest(TABLE3_WAYPOINTS_M[0], params), armed=True
        )
        sim.set_reference(traj)
        for _ in range(round(duration * RATE_HZ) // block):
            sim.advance(block, record_stride=block)
        return sim

    wall, _ = best_of(repeats, run)
    print(
        f"Simulator.advance in {block} ms blocks over {duration:.1f} s: {wall * 1e3:8.1f} ms wall"
        f" = {duration / wall:7.0f}x real time"
    )


def bench_call_overhead(params: QPSParams, repeats: int) -> None:
    start = TABLE3_WAYPOINTS_M[0]
    leg = PiecewisePolynomial.from_waypoints([start, start + [2.0, 1.0, 0.5]], [0.0, 2.0])
    limits = SafetyLimits(params.rotor_speed_max_rad_s, tracking_error_max_m=0.35)
    calls = 500

    def many(t_end):
        for _ in range(calls):
            result = simulate(
                params,
                leg,
                t_end_s=t_end,
                limits=limits,
                stop_on_violation=True,
                record_stride=10**9,
            )
        return result

    wall_leg, result = best_of(repeats, lambda: many(2.0))
    wall_empty, _ = best_of(repeats, lambda: many(0.0))
    per_call, per_empty = wall_leg / calls, wall_empty / calls
    print(
        f"simulate() on a 2 s leg ({result.n_steps} steps, status {result.status.name}): "
        f"{per_call * 1e6:7.1f} us per call = {2.0 / per_call:6.0f}x real time"
    )
    print(
        f"simulate() call overhead (same call, zero steps): {per_empty * 1e6:7.1f} us per call"
        f" = {per_empty / per_call * 100:.0f}% of the 2 s leg"
    )


def _rotorpy_params(params: QPSParams) -> dict:
    arm = params.arm_length_m
    # The paper's mixer: rotor 1 at +x, 2 at -y, 3 at -x, 4 at +y; yaw torque -k, +k, -k, +k.
    return {
        "mass": params.mass_kg,
        "Ixx": params.inertia_kg_m2[0],
        "Iyy": params.inertia_kg_m2[1],
        "Izz": params.inertia_kg_m2[2],
        "Ixy": 0.0,
        "Iyz": 0.0,
        "Ixz": 0.0,
        "num_rotors": 4,
        "rotor_radius": 0.1,
        "rotor_pos": {
            "r1": np.array([arm, 0.0, 0.0]),
            "r2": np.array([0.0, -arm, 0.0]),
            "r3": np.array([-arm, 0.0, 0.0]),
            "r4": np.array([0.0, arm, 0.0]),
        },
        "rotor_directions": np.array([-1, 1, -1, 1]),
        "rI": np.zeros(3),
        "c_Dx": 0.0,
        "c_Dy": 0.0,
        "c_Dz": 0.0,
        "k_eta": params.thrust_coeff_n_s2,
        "k_m": params.drag_coeff_n_m_s2,
        "k_d": 0.0,
        "k_z": 0.0,
        "k_h": 0.0,
        "k_flap": 0.0,
        "tau_m": 0.005,
        "rotor_speed_min": 0.0,
        "rotor_speed_max": params.rotor_speed_max_rad_s,
        "motor_noise_std": 0.0,
        "k_w": 1,
        "k_v": 10,
        "kp_att": 544,
        "kd_att": 46.64,
    }


def bench_rotorpy(params: QPSParams, traj: PiecewisePolynomial, seconds: float) -> float | None:
    try:
        from rotorpy.controllers.quadrotor_control import SE3Control
        from rotorpy.environments import Environment
        from rotorpy.vehicles.multirotor import Multirotor
    except ImportError as exc:
        print(f"rotorpy: skipped (not importable: {exc})")
        return None

    class Reference:
        """Our reference as a RotorPy trajectory (flat outputs, yaw 0)."""

        def update(self, t):
            r = traj.evaluate(min(float(t), traj.t_end_s + 1e3))
            return {
                "x": r[0],
                "x_dot": r[1],
                "x_ddot": r[2],
                "x_dddot": r[3],
                "x_ddddot": r[4],
                "yaw": 0.0,
                "yaw_dot": 0.0,
                "yaw_ddot": 0.0,
            }

    quad = _rotorpy_params(params)
    hover = params.hover_rotor_speed_rad_s
    initial = {
        "x": TABLE3_WAYPOINTS_M[0].copy(),
        "v": np.zeros(3),
        "q": np.array([0.0, 0.0, 0.0, 1.0]),
        "w": np.zeros(3),
        "wind": np.zeros(3),
        "rotor_speeds": np.full(4, hover),
    }
    env = Environment(
        vehicle=Multirotor(quad, initial_state=initial, aero=False),
        controller=SE3Control(quad),
        trajectory=Reference(),
        sim_rate=RATE_HZ,
    )
    t0 = time.perf_counter()
    result = env.run(t_final=seconds, terminate=False)
    wall = time.perf_counter() - t0
    err = np.linalg.norm(result["state"]["x"] - result["flat"]["x"], axis=1).max()
    print(
        f"rotorpy (Multirotor RK45 per step + SE3Control, 1 kHz) over {seconds:.1f} s: "
        f"{wall:.2f} s wall = {seconds / wall:.2f}x real time "
        f"(exit {result['exit'].name}, max error {err * 100:.2f} cm)"
    )
    return wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--rotorpy-seconds",
        type=float,
        default=None,
        help="simulated seconds for RotorPy (default: the whole mission)",
    )
    parser.add_argument("--no-rotorpy", action="store_true")
    args = parser.parse_args()

    params = QPSParams()
    traj = PiecewisePolynomial.from_waypoints(TABLE3_WAYPOINTS_M, TABLE3_TIMES_S)
    duration = traj.t_end_s - traj.t_start_s
    wall_ours = bench_full_loop(params, traj, args.repeats)
    bench_simulator(params, traj, args.repeats)
    bench_call_overhead(params, args.repeats)
    if args.no_rotorpy:
        print("rotorpy: skipped (--no-rotorpy)")
        return
    seconds = duration if args.rotorpy_seconds is None else min(args.rotorpy_seconds, duration)
    wall_rotorpy = bench_rotorpy(params, traj, seconds)
    if wall_rotorpy is None:
        return
    if seconds == duration:
        ours_same, scope = wall_ours, "same 150.4 s mission"
    else:
        ours_same, _ = best_of(args.repeats, lambda: simulate(params, traj, t_end_s=seconds))
        scope = f"same first {seconds:.1f} s of the mission"
    print(
        f"ratio rotorpy / qpsfly wall time ({scope}, both 1 kHz, ours recording every step): "
        f"{wall_rotorpy / ours_same:.0f}x (qpsfly {seconds / ours_same:.0f}x real time, "
        f"rotorpy {seconds / wall_rotorpy:.2f}x)"
    )


if __name__ == "__main__":
    main()
