"""The numba inner loop: reference + FL controller + RK4 plant + monitor over n steps.

Everything here works on flat float64 arrays so that one call runs a whole leg (planner) or
a block of steps (SITL) without returning to Python. The maths is the scalar form of
:mod:`qpsfly.dynamics.kinematics`, :mod:`~qpsfly.dynamics.controller`,
:mod:`~qpsfly.dynamics.mixer` and :mod:`~qpsfly.dynamics.plant`; the tests cross-check them.

Compilation: ``error_model="numpy"`` (a float division by zero gives inf or nan, which the
monitor's finiteness checks turn into a fault, instead of a ZeroDivisionError raised out
of the kernel) leaves out the per-division zero tests: the campus flight steps ~20 %
faster (``tools/bench_dynamics.py``) with bit-identical results. The two entry points
release the GIL (``nogil=True``): a SITL run in a thread beside its ground station (the
pytest fixtures) lets the ground's thread run while the physics does.

A vehicle waiting on the ground (disarmed, resting, its rotors stopped) is at a fixed point
of the step: a step leaves every state variable unchanged to the bit. :func:`run` notices
that and counts the steps up to the next one it must evaluate (a sample, a row of
extrema, the end) instead of running them, with the same result; a SITL idling at
``--speedup max`` before its ground station arms it costs one step per sample.

Layouts (indices are the module constants below)
-------------------------------------------------
state (STATE_SIZE,): r (3), r' (3), euler (3), euler rates (3), p, p' (controller),
    applied rotor speeds (4), on-ground flag, armed flag, disturbance observer (v hat (3),
    d hat (3)).

Disturbance observer (beyond the paper; ``prm[PRM_DOB_OMEGA]`` = omega > 0 turns it on):
per axis  v_hat' = a_model + d_hat + 2 omega (v - v_hat),  d_hat' = omega^2 (v - v_hat),
a_model = (p/m) b3 - g e3 the acceleration the FL model predicts; d_hat estimates what the
model leaves out (drag, wind), and the controller's r'' becomes a_model + d_hat, so a
constant disturbance leaves no steady tracking error. Reset while disarmed or resting on
the ground (thrust below the weight).
prm (PRM_SIZE,): physical parameters, plant options, limits, law and thresholds, and the
    wind (ENU velocity of the air, m/s; the SITL updates it between blocks).
hcoeffs (K, n_coeffs, 5, 3): the reference's K pieces, p and its first four derivatives,
    highest power first (:func:`horner_coefficients`); breaks (K + 1,) their knots, s.
rec (n, REC_SIZE): one row per recorded sample (columns REC_*; time as float ns).
viol (N_VIOLATION_KINDS, 3): per kind [seen, time_ns, value] of the first violation.
extrema (N_EXTREMA,): max commanded rotor speed, min commanded rotor speed, max tracking
    error, max flown horizontal ground speed, climb rate, descent rate (m/s), and the least
    cos(tilt) = b3 . e3 of the flown attitude.

Body drag (beyond the paper) acts on the air-relative velocity v_air = r' - wind:
F = -(c1 + c2 |v_air|) v_air, c1 = prm[PRM_DRAG] (N s/m), c2 = prm[PRM_DRAG_QUAD]
(N s^2/m^2). The kinematic limits (prm[PRM_LIM_*]; inf, or -2 for the tilt cosine, when not
configured) are checked on the flown state, like the rotor and tracking bounds.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# --- state layout
ST_R, ST_V, ST_EUL, ST_RATE = 0, 3, 6, 9
ST_P, ST_DP = 12, 13
ST_ROTOR = 14
ST_ON_GROUND = 18
ST_ARMED = 19
ST_DOB_V = 20  # disturbance observer: velocity estimate (3)
ST_DOB_D = 23  # disturbance observer: unmodelled acceleration estimate (3)
STATE_SIZE = 26
#: Rotor offset inside the 16-vector [body (12), rotors (4)] that RK4 integrates.
Y_ROTOR = 12

# --- parameter layout
(
    PRM_MASS,
    PRM_GRAVITY,
    PRM_JX,
    PRM_JY,
    PRM_JZ,
    PRM_B,
    PRM_K,
    PRM_ARM,
    PRM_SMAX_PLANT,
    PRM_TAU_MOTOR,
    PRM_DRAG,
    PRM_HAS_GROUND,
    PRM_GROUND_Z,
    PRM_LIM_SMAX,
    PRM_LIM_SMIN,
    PRM_LIM_TRACK,
    PRM_LAW_FEEDFORWARD,
    PRM_STOP_ON_VIOLATION,
    PRM_THRUST_SINGULAR,
    PRM_COS_SINGULAR,
    PRM_WIND_X,
    PRM_WIND_Y,
    PRM_WIND_Z,
    PRM_DOB_OMEGA,
    PRM_DRAG_QUAD,
    PRM_LIM_HSPEED,
    PRM_LIM_CLIMB,
    PRM_LIM_DESCENT,
    PRM_LIM_TILT_COS,
    PRM_YAW_ROI,
    PRM_YAW_TARGET,
    PRM_ROI_X,
    PRM_ROI_Y,
    PRM_YAW_T0,
    PRM_YAW_OFFSET0,
    PRM_YAW_SLEW_S,
) = range(36)
PRM_SIZE = 36

#: Within this horizontal distance of the region of interest (m) the bearing's rate and
#: acceleration are those at this distance: a pass over the ROI turns, it does not spin.
ROI_NEAR_M = 10.0

# --- record columns
REC_T_NS = 0
REC_BODY = 1  # r, r', euler, euler rates (12)
REC_OMEGA = 13  # body rates (3)
REC_THRUST = 16
REC_ROTOR = 17  # applied (4)
REC_CMD = 21  # commanded, signed (4)
REC_REF = 25  # reference (5 x 3, row-major)
REC_ERR = 40
REC_SIZE = 41

# --- exit codes (mapped to ExitStatus in simulate.py)
CODE_COMPLETED = 0
CODE_VIOLATION = 1
CODE_SINGULAR_THRUST = 2
CODE_SINGULAR_ATTITUDE = 3
CODE_NONFINITE = 4

# --- violation kinds (rows of viol)
VK_ROTOR_HIGH = 0
VK_ROTOR_LOW = 1
VK_TRACKING = 2
VK_HSPEED = 3
VK_CLIMB = 4
VK_DESCENT = 5
VK_TILT = 6
N_VIOLATION_KINDS = 7

# --- extrema slots (every armed step)
EX_ROTOR_MAX, EX_ROTOR_MIN, EX_TRACKING = 0, 1, 2
EX_HSPEED, EX_CLIMB, EX_DESCENT = 3, 4, 5
EX_TILT_COS = 6  # the smallest cos(tilt) = b3 . e3 seen
#: The extrema before any step (what a max or min starts from).
EXTREMA_START = (-np.inf, np.inf, -np.inf, 0.0, -np.inf, -np.inf, np.inf)
N_EXTREMA = 7


@njit(cache=True, inline="always", error_model="numpy")
def eval_reference(t, breaks, hcoeffs, seg, out):
    """Fill out (5, 3) with the reference at t; returns the piece index used (a cursor).

    hcoeffs (K, n_coeffs, 5, 3): piece k's coefficient of tau^(n_coeffs - 1 - j) in
    hcoeffs[k, j] for p and its first four derivatives (:func:`horner_coefficients`). The
    fifteen Horner sums run side by side, one power at a time: each sum does the same
    operations in the same order as on its own, and the fifteen do not wait on each other.
    """
    n_pieces = hcoeffs.shape[0]
    hold = False
    if t <= breaks[0]:
        seg = 0
        tau = 0.0
        hold = t < breaks[0]
    elif t >= breaks[n_pieces]:
        seg = n_pieces - 1
        tau = breaks[n_pieces] - breaks[n_pieces - 1]
        hold = t > breaks[n_pieces]
    else:
        while seg < n_pieces - 1 and t >= breaks[seg + 1]:
            seg += 1
        while seg > 0 and t < breaks[seg]:
            seg -= 1
        tau = t - breaks[seg]
    for d in range(5):
        for i in range(3):
            out[d, i] = 0.0
    for j in range(hcoeffs.shape[1]):
        for d in range(5):
            for i in range(3):
                out[d, i] = out[d, i] * tau + hcoeffs[seg, j, d, i]
    if hold:
        for d in range(1, 5):
            for i in range(3):
                out[d, i] = 0.0
    return seg


def horner_coefficients(dcoeffs):
    """(K, 5, 3, n_coeffs) coefficients, lowest power first (``derivative_coeffs``) -> the
    (K, n_coeffs, 5, 3) layout of :func:`eval_reference`, highest power first, C-contiguous."""
    return np.ascontiguousarray(np.moveaxis(dcoeffs[..., ::-1], 3, 1))


@njit(cache=True, inline="always", error_model="numpy")
def yaw_reference(t, ref, prm, out):
    """Fill out[0:3] with the yaw reference psi_d, psi_d', psi_d'' (rad, ENU yaw from east).

    The target is a fixed heading (PRM_YAW_TARGET) or, with PRM_YAW_ROI, the bearing from
    the position reference to the region of interest (ROI_X, ROI_Y), derivatives from the
    reference's velocity and acceleration. A change of target starts at PRM_YAW_T0 from
    the heading then: the difference PRM_YAW_OFFSET0 fades out along a quintic over
    PRM_YAW_SLEW_S seconds (the autopilot's yaw slew). All zero: psi_d = 0.
    """
    psi = prm[PRM_YAW_TARGET]
    rate = 0.0
    acc = 0.0
    if prm[PRM_YAW_ROI] > 0.5:
        dx = prm[PRM_ROI_X] - ref[0, 0]
        dy = prm[PRM_ROI_Y] - ref[0, 1]
        vx, vy = -ref[1, 0], -ref[1, 1]  # d' = -p'
        ax, ay = -ref[2, 0], -ref[2, 1]
        q = dx * dx + dy * dy
        near = ROI_NEAR_M * ROI_NEAR_M
        if q > 1e-12:
            psi = math.atan2(dy, dx)
        n = dx * vy - dy * vx
        if q > near:
            rate = n / q
            acc = ((dx * ay - dy * ax) * q - n * 2.0 * (dx * vx + dy * vy)) / (q * q)
        else:
            rate = n / near
            acc = (dx * ay - dy * ax) / near
    slew = prm[PRM_YAW_SLEW_S]
    if slew > 0.0:
        s = (t - prm[PRM_YAW_T0]) / slew
        if s < 1.0:
            s = max(s, 0.0)
            off = prm[PRM_YAW_OFFSET0]
            psi += off * (1.0 - s * s * s * (10.0 - 15.0 * s + 6.0 * s * s))
            rate -= off * 30.0 * s * s * (1.0 - s) * (1.0 - s) / slew
            acc -= off * 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / (slew * slew)
    out[0] = psi
    out[1] = rate
    out[2] = acc


@njit(cache=True, inline="always", error_model="numpy")
def _euler_trig(a):
    """(cos phi, sin phi, cos theta, sin theta, cos psi, sin psi) of the Euler angles in
    ``a[ST_EUL:ST_EUL + 3]`` (a state, or the 16-vector RK4 integrates)."""
    phi, theta, psi = a[ST_EUL], a[ST_EUL + 1], a[ST_EUL + 2]
    return (math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta), math.cos(psi),
            math.sin(psi))


@njit(cache=True, inline="always", error_model="numpy")
def derivative(y, target, prm, dy):
    """dy/dt of the body (12) and the rotor speeds (4) for rotor targets (4)."""
    cf, sf, ct, st, cp, sp = _euler_trig(y)
    _derivative(y, cf, sf, ct, st, cp, sp, target, prm, dy)


@njit(cache=True, inline="always", error_model="numpy")
def _derivative(y, cf, sf, ct, st, cp, sp, target, prm, dy):
    """:func:`derivative` given the cosines and sines of y's Euler angles (phi, theta, psi)."""
    m = prm[PRM_MASS]
    b = prm[PRM_B]
    bl = b * prm[PRM_ARM]
    kq = prm[PRM_K]
    jx, jy, jz = prm[PRM_JX], prm[PRM_JY], prm[PRM_JZ]
    q0 = y[Y_ROTOR] * y[Y_ROTOR]
    q1 = y[Y_ROTOR + 1] * y[Y_ROTOR + 1]
    q2 = y[Y_ROTOR + 2] * y[Y_ROTOR + 2]
    q3 = y[Y_ROTOR + 3] * y[Y_ROTOR + 3]
    thrust = b * (q0 + q1 + q2 + q3)
    tau_phi = bl * (q3 - q1)
    tau_theta = bl * (q2 - q0)
    tau_psi = kq * (q1 + q3 - q0 - q2)
    dphi, dtheta, dpsi = y[ST_RATE], y[ST_RATE + 1], y[ST_RATE + 2]
    b3x = cf * st * cp + sf * sp
    b3y = cf * st * sp - sf * cp
    b3z = cf * ct
    a = thrust / m
    # drag on the velocity relative to the air (wind = the air's ENU velocity):
    # F = -(c1 + c2 |v_air|) v_air
    vax = y[3] - prm[PRM_WIND_X]
    vay = y[4] - prm[PRM_WIND_Y]
    vaz = y[5] - prm[PRM_WIND_Z]
    drag = prm[PRM_DRAG] / m
    if prm[PRM_DRAG_QUAD] > 0.0:
        drag += prm[PRM_DRAG_QUAD] / m * math.sqrt(vax * vax + vay * vay + vaz * vaz)
    dy[0] = y[3]
    dy[1] = y[4]
    dy[2] = y[5]
    dy[3] = a * b3x - drag * vax
    dy[4] = a * b3y - drag * vay
    dy[5] = a * b3z - prm[PRM_GRAVITY] - drag * vaz
    dy[6] = dphi
    dy[7] = dtheta
    dy[8] = dpsi
    # omega_B = W eta'
    wx = dphi - st * dpsi
    wy = cf * dtheta + sf * ct * dpsi
    wz = -sf * dtheta + cf * ct * dpsi
    # J omega'_B = tau_B - omega_B x J omega_B
    ax = (tau_phi - (wy * jz * wz - wz * jy * wy)) / jx
    ay = (tau_theta - (wz * jx * wx - wx * jz * wz)) / jy
    az = (tau_psi - (wx * jy * wy - wy * jx * wx)) / jz
    # eta'' = W^{-1} (omega'_B - W' eta')
    rx = ax + ct * dtheta * dpsi
    ry = ay - (-sf * dphi * dtheta + (cf * ct * dphi - sf * st * dtheta) * dpsi)
    rz = az - (-cf * dphi * dtheta + (-sf * ct * dphi - cf * st * dtheta) * dpsi)
    tt = st / ct
    dy[9] = rx + sf * tt * ry + cf * tt * rz
    dy[10] = cf * ry - sf * rz
    dy[11] = (sf * ry + cf * rz) / ct
    tau_m = prm[PRM_TAU_MOTOR]
    for i in range(4):
        if tau_m > 0.0:
            dy[Y_ROTOR + i] = (target[i] - y[Y_ROTOR + i]) / tau_m
        else:
            dy[Y_ROTOR + i] = 0.0


@njit(cache=True, inline="always", error_model="numpy")
def controller(state, ref, prm, gains, u, sq, work):
    """FL controller: fills u (4) = (p'', phi'', theta'', psi'') and sq (4) = s_i^2.

    work is a scratch array of >= 21 floats (no allocation per step); work[18:21] holds the
    yaw reference (psi_d, psi_d', psi_d''), see :func:`yaw_reference`.
    """
    cf, sf, ct, st, cp, sp = _euler_trig(state)
    _controller(state, cf, sf, ct, st, cp, sp, ref, prm, gains, u, sq, work)


@njit(cache=True, inline="always", error_model="numpy")
def _controller(state, cf, sf, ct, st, cp, sp, ref, prm, gains, u, sq, work):
    """:func:`controller` given the cosines and sines of the state's Euler angles."""
    m = prm[PRM_MASS]
    g = prm[PRM_GRAVITY]
    p = state[ST_P]
    dp = state[ST_DP]
    psi = state[ST_EUL + 2]
    dphi, dtheta, dpsi = state[ST_RATE], state[ST_RATE + 1], state[ST_RATE + 2]
    b1 = (ct * cp, ct * sp, -st)
    b2 = (sf * st * cp - cf * sp, sf * st * sp + cf * cp, sf * ct)
    b3 = (cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * ct)
    d2 = (-sp, cp, 0.0)
    # omega = psi' e3 + theta' d2 + phi' b1 (world)
    w = (dtheta * d2[0] + dphi * b1[0], dtheta * d2[1] + dphi * b1[1], dphi * b1[2] + dpsi)
    # N_omega = theta' psi' e3 x d2 + phi' (psi' e3 + theta' d2) x b1
    h0 = dtheta * d2[0]
    h1 = dtheta * d2[1]
    h2 = dpsi
    nw0 = dtheta * dpsi * (-cp) + dphi * (h1 * b1[2] - h2 * b1[1])
    nw1 = dtheta * dpsi * (-sp) + dphi * (h2 * b1[0] - h0 * b1[2])
    nw2 = dphi * (h0 * b1[1] - h1 * b1[0])
    # omega x b3 and omega x (omega x b3)
    wb0 = w[1] * b3[2] - w[2] * b3[1]
    wb1 = w[2] * b3[0] - w[0] * b3[2]
    wb2 = w[0] * b3[1] - w[1] * b3[0]
    wwb0 = w[1] * wb2 - w[2] * wb1
    wwb1 = w[2] * wb0 - w[0] * wb2
    wwb2 = w[0] * wb1 - w[1] * wb0
    nb0 = nw1 * b3[2] - nw2 * b3[1]
    nb1 = nw2 * b3[0] - nw0 * b3[2]
    nb2 = nw0 * b3[1] - nw1 * b3[0]
    # flat error e = z_d - z
    e = work[0:14]
    for i in range(3):
        e[i] = ref[0, i] - state[ST_R + i]
        e[3 + i] = ref[1, i] - state[ST_V + i]
    e[6] = ref[2, 0] - p / m * b3[0]
    e[7] = ref[2, 1] - p / m * b3[1]
    e[8] = ref[2, 2] - (p / m * b3[2] - g)
    if prm[PRM_DOB_OMEGA] > 0.0:
        for i in range(3):
            e[6 + i] -= state[ST_DOB_D + i]
    e[9] = ref[3, 0] - (dp * b3[0] + p * wb0) / m
    e[10] = ref[3, 1] - (dp * b3[1] + p * wb1) / m
    e[11] = ref[3, 2] - (dp * b3[2] + p * wb2) / m
    # the heading error the short way round; inside [0, 2 pi) the modulo is the identity
    # (fmod is exact), so only a wrapped heading pays for the library call
    shifted = work[18] - psi + math.pi
    if not 0.0 <= shifted < 2.0 * math.pi:
        shifted = shifted % (2.0 * math.pi)
    e[12] = shifted - math.pi
    e[13] = work[19] - dpsi
    v = work[14:18]
    for r in range(4):
        acc = 0.0
        for c in range(14):
            acc += gains[r, c] * e[c]
        v[r] = acc
    if prm[PRM_LAW_FEEDFORWARD] > 0.5:
        for i in range(3):
            v[i] += ref[4, i]
        v[3] += work[20]
    u4 = v[3]
    # rhs = v - N - (p/m) (e3 x b3) u4, e3 x b3 = (-b3y, b3x, 0)
    r0 = v[0] - (2.0 * dp * wb0 + p * nb0 + p * wwb0) / m + p / m * b3[1] * u4
    r1 = v[1] - (2.0 * dp * wb1 + p * nb1 + p * wwb1) / m - p / m * b3[0] * u4
    r2 = v[2] - (2.0 * dp * wb2 + p * nb2 + p * wwb2) / m
    u[0] = m * (b3[0] * r0 + b3[1] * r1 + b3[2] * r2)
    u[1] = -m * (b2[0] * r0 + b2[1] * r1 + b2[2] * r2) / p
    u[2] = m * (b1[0] * r0 + b1[1] * r1 + b1[2] * r2) / (p * cf)
    u[3] = u4
    # omega' (world) = u2 b1 + u3 d2 + u4 e3 + N_omega; body axes by projection on b_h
    od0 = u[1] * b1[0] + u[2] * d2[0] + nw0
    od1 = u[1] * b1[1] + u[2] * d2[1] + nw1
    od2 = u[1] * b1[2] + u4 + nw2
    jx, jy, jz = prm[PRM_JX], prm[PRM_JY], prm[PRM_JZ]
    odx = b1[0] * od0 + b1[1] * od1 + b1[2] * od2
    ody = b2[0] * od0 + b2[1] * od1 + b2[2] * od2
    odz = b3[0] * od0 + b3[1] * od1 + b3[2] * od2
    wx = dphi - st * dpsi
    wy = cf * dtheta + sf * ct * dpsi
    wz = -sf * dtheta + cf * ct * dpsi
    tau_phi = jx * odx + (wy * jz * wz - wz * jy * wy)
    tau_theta = jy * ody + (wz * jx * wx - wx * jz * wz)
    tau_psi = jz * odz + (wx * jy * wy - wy * jx * wx)
    b = prm[PRM_B]
    bl = b * prm[PRM_ARM]
    base = p / (4.0 * b)
    yaw = tau_psi / (4.0 * prm[PRM_K])
    sq[0] = base - tau_theta / (2.0 * bl) - yaw
    sq[1] = base - tau_phi / (2.0 * bl) + yaw
    sq[2] = base + tau_theta / (2.0 * bl) - yaw
    sq[3] = base + tau_phi / (2.0 * bl) + yaw


@njit(cache=True, inline="always", error_model="numpy")
def _model_acceleration(state, cf, sf, ct, st, cp, sp, m, g, out):
    """a_model = (p/m) b3 - g e3 (3,) of a kernel state: what the FL model predicts.

    cf ... sp are the cosines and sines of the state's Euler angles (phi, theta, psi).
    """
    pm = state[ST_P] / m
    out[0] = pm * (cf * st * cp + sf * sp)
    out[1] = pm * (cf * st * sp - sf * cp)
    out[2] = pm * cf * ct - g


@njit(cache=True, nogil=True, error_model="numpy")
def run(
    state,
    prm,
    gains,
    breaks,
    hcoeffs,
    t0_ns,
    dt_ns,
    n_steps,
    stride,
    final_eval,
    rec,
    viol_rows,
    ext_rows,
    row_steps,
):
    """Run up to n_steps physics steps from t0_ns (state updated in place).

    Samples are recorded at the start of every stride-th step, and (final_eval) at the end
    point, which is evaluated (reference, controller, monitor) without a physics step.
    The extrema and first violations of steps ``r * row_steps`` to ``(r + 1) * row_steps
    - 1`` go to ``ext_rows[r]`` and ``viol_rows[r]`` (one row for a whole run when
    ``row_steps`` exceeds it; per stride for the SITL, :func:`run_strides`).

    Returns
    -------
    (code, steps_done, n_recorded, rows_used)
    """
    dt = dt_ns * 1e-9
    m = prm[PRM_MASS]
    weight = m * prm[PRM_GRAVITY]
    b = prm[PRM_B]
    smax_plant = prm[PRM_SMAX_PLANT]
    lag = prm[PRM_TAU_MOTOR] > 0.0
    stop_on_violation = prm[PRM_STOP_ON_VIOLATION] > 0.5
    ref = np.empty((5, 3))
    u = np.zeros(4)
    sq = np.zeros(4)
    cmd = np.zeros(4)
    work = np.zeros(21)
    a_start = np.zeros(3)  # disturbance observer: model acceleration at the step's start
    a_end = np.zeros(3)
    have_a_start = False
    target = np.zeros(4)
    y0 = np.empty(16)
    previous = np.empty(STATE_SIZE)
    yt = np.empty(16)
    k1 = np.empty(16)
    k2 = np.empty(16)
    k3 = np.empty(16)
    k4 = np.empty(16)
    seg = 0
    n_rec = 0
    steps_done = 0
    code = CODE_COMPLETED
    last = n_steps if final_eval else n_steps - 1
    row = 0
    next_row_k = row_steps
    extrema = ext_rows[0]
    viol = viol_rows[0]
    state_bits = state.view(np.int64)
    previous_bits = previous.view(np.int64)
    # cosines and sines of the current state's Euler angles (phi, theta, psi), computed
    # once per state: the controller, RK4's first stage, the record and the observer share them
    cf, sf, ct, st, cp, sp = _euler_trig(state)
    k = -1
    while k < last:
        k += 1
        if k == next_row_k:
            row += 1
            next_row_k += row_steps
            extrema = ext_rows[row]
            viol = viol_rows[row]
        t_ns = t0_ns + k * dt_ns
        t = t_ns * 1e-9
        seg = eval_reference(t, breaks, hcoeffs, seg, ref)
        yaw_reference(t, ref, prm, work[18:21])
        armed = state[ST_ARMED] > 0.5
        # Armed, tilting to or past 90 deg is the end of the controller (M singular); the
        # plant itself is only singular at |theta| = 90 deg.
        if abs(ct) < prm[PRM_COS_SINGULAR] or (
            armed and (cf < prm[PRM_COS_SINGULAR] or ct < prm[PRM_COS_SINGULAR])
        ):
            code = CODE_SINGULAR_ATTITUDE
            break
        if armed:
            if not state[ST_P] > prm[PRM_THRUST_SINGULAR]:
                code = CODE_SINGULAR_THRUST
                break
            _controller(state, cf, sf, ct, st, cp, sp, ref, prm, gains, u, sq, work)
            for i in range(4):
                cmd[i] = math.sqrt(sq[i]) if sq[i] >= 0.0 else -math.sqrt(-sq[i])
        else:
            for i in range(4):
                u[i] = 0.0
                cmd[i] = 0.0
        finite = True
        for i in range(4):
            if not math.isfinite(cmd[i]):
                finite = False
        if not finite:
            code = CODE_NONFINITE
            break
        for i in range(4):
            target[i] = min(max(cmd[i], 0.0), smax_plant)
            if not lag:
                state[ST_ROTOR + i] = target[i]
        ex = state[ST_R] - ref[0, 0]
        ey = state[ST_R + 1] - ref[0, 1]
        ez = state[ST_R + 2] - ref[0, 2]
        err = math.sqrt(ex * ex + ey * ey + ez * ez)
        stop = False
        if armed:
            cmax = max(max(cmd[0], cmd[1]), max(cmd[2], cmd[3]))
            cmin = min(min(cmd[0], cmd[1]), min(cmd[2], cmd[3]))
            extrema[0] = max(extrema[0], cmax)
            extrema[1] = min(extrema[1], cmin)
            extrema[2] = max(extrema[2], err)
            if cmax > prm[PRM_LIM_SMAX]:
                if viol[VK_ROTOR_HIGH, 0] == 0.0:
                    viol[VK_ROTOR_HIGH, 0] = 1.0
                    viol[VK_ROTOR_HIGH, 1] = t_ns
                    viol[VK_ROTOR_HIGH, 2] = cmax
                stop = stop_on_violation
            if cmin < prm[PRM_LIM_SMIN]:
                if viol[VK_ROTOR_LOW, 0] == 0.0:
                    viol[VK_ROTOR_LOW, 0] = 1.0
                    viol[VK_ROTOR_LOW, 1] = t_ns
                    viol[VK_ROTOR_LOW, 2] = cmin
                stop = stop_on_violation
            if err > prm[PRM_LIM_TRACK]:
                if viol[VK_TRACKING, 0] == 0.0:
                    viol[VK_TRACKING, 0] = 1.0
                    viol[VK_TRACKING, 1] = t_ns
                    viol[VK_TRACKING, 2] = err
                stop = stop_on_violation
            # kinematic limits on the flown state (ground speed, vertical rate, tilt)
            hs = math.sqrt(state[ST_V] * state[ST_V] + state[ST_V + 1] * state[ST_V + 1])
            vz = state[ST_V + 2]
            tilt_cos = cf * ct
            extrema[EX_HSPEED] = max(extrema[EX_HSPEED], hs)
            extrema[EX_CLIMB] = max(extrema[EX_CLIMB], vz)
            extrema[EX_DESCENT] = max(extrema[EX_DESCENT], -vz)
            extrema[EX_TILT_COS] = min(extrema[EX_TILT_COS], tilt_cos)
            if hs > prm[PRM_LIM_HSPEED]:
                stop = _flag(viol, VK_HSPEED, t_ns, hs) or stop
            if vz > prm[PRM_LIM_CLIMB]:
                stop = _flag(viol, VK_CLIMB, t_ns, vz) or stop
            if -vz > prm[PRM_LIM_DESCENT]:
                stop = _flag(viol, VK_DESCENT, t_ns, -vz) or stop
            if tilt_cos < prm[PRM_LIM_TILT_COS]:
                stop = _flag(viol, VK_TILT, t_ns, tilt_cos) or stop
            stop = stop and stop_on_violation
        if k % stride == 0 or (final_eval and k == last) or stop:
            rec[n_rec, REC_T_NS] = t_ns
            for i in range(12):
                rec[n_rec, REC_BODY + i] = state[i]
            dphi, dtheta, dpsi = state[ST_RATE], state[ST_RATE + 1], state[ST_RATE + 2]
            rec[n_rec, REC_OMEGA] = dphi - st * dpsi
            rec[n_rec, REC_OMEGA + 1] = cf * dtheta + sf * ct * dpsi
            rec[n_rec, REC_OMEGA + 2] = -sf * dtheta + cf * ct * dpsi
            thrust = 0.0
            for i in range(4):
                s = state[ST_ROTOR + i]
                thrust += b * s * s
                rec[n_rec, REC_ROTOR + i] = s
                rec[n_rec, REC_CMD + i] = cmd[i]
            rec[n_rec, REC_THRUST] = thrust
            for d in range(5):
                for i in range(3):
                    rec[n_rec, REC_REF + 3 * d + i] = ref[d, i]
            rec[n_rec, REC_ERR] = err
            n_rec += 1
        if stop:
            code = CODE_VIOLATION
            break
        if k == n_steps:
            break
        # ---- RK4 step of the body and the rotor speeds, rotor targets held
        for i in range(STATE_SIZE):
            previous[i] = state[i]
        cf0, sf0, ct0, st0, cp0, sp0 = cf, sf, ct, st, cp, sp
        _pack(state, y0)
        _derivative(y0, cf, sf, ct, st, cp, sp, target, prm, k1)
        for i in range(16):
            yt[i] = y0[i] + 0.5 * dt * k1[i]
        derivative(yt, target, prm, k2)
        for i in range(16):
            yt[i] = y0[i] + 0.5 * dt * k2[i]
        derivative(yt, target, prm, k3)
        for i in range(16):
            yt[i] = y0[i] + dt * k3[i]
        derivative(yt, target, prm, k4)
        for i in range(16):
            y0[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        _unpack(y0, state)
        # ---- controller states (dynamic extension), exact for u1 held over the step
        if armed:
            state[ST_P] += state[ST_DP] * dt + 0.5 * u[0] * dt * dt
            state[ST_DP] += u[0] * dt
        else:
            thrust = 0.0
            for i in range(4):
                s = state[ST_ROTOR + i]
                thrust += b * s * s
            state[ST_P] = thrust
            state[ST_DP] = 0.0
        # ---- ground contact
        resting = False
        if prm[PRM_HAS_GROUND] > 0.5 and state[ST_R + 2] <= prm[PRM_GROUND_Z]:
            thrust = 0.0
            for i in range(4):
                s = state[ST_ROTOR + i]
                thrust += b * s * s
            vertical = thrust * math.cos(state[ST_EUL]) * math.cos(state[ST_EUL + 1])
            state[ST_R + 2] = prm[PRM_GROUND_Z]
            if vertical < weight:
                # resting: static friction holds it where it was (the wind's drag must not
                # slide a landed vehicle). Light on its feet (thrust >= weight) it may move
                # sideways: a plan's first leg can start almost level from the ground.
                state[ST_R] = previous[ST_R]
                state[ST_R + 1] = previous[ST_R + 1]
                resting = True
                for i in range(3):
                    state[ST_V + i] = 0.0
                    state[ST_RATE + i] = 0.0
                state[ST_EUL] = 0.0
                state[ST_EUL + 1] = 0.0
                state[ST_ON_GROUND] = 1.0
            else:
                # In contact but pushing off: stop any sinking, lift-off next step.
                state[ST_V + 2] = max(state[ST_V + 2], 0.0)
                state[ST_ON_GROUND] = 1.0
        else:
            state[ST_ON_GROUND] = 0.0
        # the trigonometry of the step's end state serves the observer and the next step
        cf, sf, ct, st, cp, sp = _euler_trig(state)
        # ---- disturbance observer: the model's acceleration by the trapezoid rule over
        # the step (so that v_hat integrates it as accurately as RK4 integrates v and a
        # calm flight leaves d_hat near zero), the correction terms explicitly
        omega = prm[PRM_DOB_OMEGA]
        if omega > 0.0:
            # light on its feet it is flying as far as the observer is concerned (the wind
            # acts on it); only resting or disarmed is there nothing to estimate
            if armed and not resting:
                # the step's start is the previous step's end: evaluate each state once
                if not have_a_start:
                    _model_acceleration(previous, cf0, sf0, ct0, st0, cp0, sp0, m,
                                        prm[PRM_GRAVITY], a_start)
                _model_acceleration(state, cf, sf, ct, st, cp, sp, m, prm[PRM_GRAVITY], a_end)
                for i in range(3):
                    innovation = previous[ST_V + i] - previous[ST_DOB_V + i]
                    state[ST_DOB_V + i] = previous[ST_DOB_V + i] + dt * (
                        0.5 * (a_start[i] + a_end[i]) + previous[ST_DOB_D + i]
                        + 2.0 * omega * innovation)
                    state[ST_DOB_D + i] = previous[ST_DOB_D + i] + dt * omega * omega * innovation
                    a_start[i] = a_end[i]
                have_a_start = True
            else:
                have_a_start = False
                for i in range(3):
                    state[ST_DOB_V + i] = state[ST_V + i]
                    state[ST_DOB_D + i] = 0.0
        steps_done += 1
        finite = True
        for i in range(18):
            if not math.isfinite(state[i]):
                finite = False
        if not finite:
            # Keep the last finite state: the caller never sees NaN.
            for i in range(STATE_SIZE):
                state[i] = previous[i]
            steps_done -= 1
            code = CODE_NONFINITE
            break
        # Disarmed and resting, a step that left every state variable unchanged to the bit
        # found a fixed point: with the rotor targets zero and the parameters constant over
        # the call, every later step until an evaluated one (a sample, a row, the end) would
        # leave it unchanged too, and a disarmed step records nothing else. Those steps are
        # counted, not run: a vehicle waiting on the ground costs one step per sample.
        if not armed and resting:
            fixed = True
            for i in range(STATE_SIZE):
                if state_bits[i] != previous_bits[i]:
                    fixed = False
                    break
            if fixed:
                resume = min((k // stride + 1) * stride, next_row_k, n_steps)
                steps_done += resume - k - 1
                k = resume - 1
    return code, steps_done, n_rec, row + 1


@njit(cache=True, inline="always", error_model="numpy")
def _flag(viol, kind, t_ns, value):
    """Record the first violation of ``kind``; always True (a violation happened)."""
    if viol[kind, 0] == 0.0:
        viol[kind, 0] = 1.0
        viol[kind, 1] = t_ns
        viol[kind, 2] = value
    return True


@njit(cache=True, inline="always", error_model="numpy")
def _pack(state, y):
    """state -> the 16-vector [body (12), rotors (4)] that derivative() works on."""
    for i in range(12):
        y[i] = state[i]
    for i in range(4):
        y[12 + i] = state[ST_ROTOR + i]


@njit(cache=True, inline="always", error_model="numpy")
def _unpack(y, state):
    for i in range(12):
        state[i] = y[i]
    for i in range(4):
        state[ST_ROTOR + i] = y[12 + i]


@njit(cache=True, nogil=True, error_model="numpy")
def run_strides(
    state,
    prm,
    gains,
    breaks,
    hcoeffs,
    t0_ns,
    dt_ns,
    n_steps,
    stride,
    rec,
    viol,
    ext,
    per_stride,
    total,
):
    """:func:`run` stride by stride: each stride's extrema in ``ext[j]`` and its first
    violations in ``viol[j]`` (shape (n_strides, N_VIOLATION_KINDS, 3), zeros on entry);
    one sample at the start of every stride (two for a stride that ends early, its stop
    recorded too). One loop, not one call per stride (a call costs about a microsecond,
    5 % of a stride), and the reductions done here, not in numpy calls: ``ext`` is
    initialised here, ``per_stride[j]`` gets stride j's (max rotor, min rotor, max
    tracking) with nan for a stride without an armed step, ``total`` the whole block's
    extrema.

    Returns
    -------
    (code, steps_done, n_recorded, strides_run, any_violation)
    """
    for r in range(ext.shape[0]):
        for i in range(ext.shape[1]):
            ext[r, i] = EXTREMA_START[i]
    code, done, n_rec, j = run(state, prm, gains, breaks, hcoeffs, t0_ns, dt_ns, n_steps,
                               stride, False, rec, viol, ext, stride)
    for i in range(total.shape[0]):
        total[i] = EXTREMA_START[i]
    flagged = False
    for r in range(j):
        for i in range(total.shape[0]):
            if i == EX_ROTOR_MIN or i == EX_TILT_COS:
                total[i] = min(total[i], ext[r, i])
            else:
                total[i] = max(total[i], ext[r, i])
        ran = math.isfinite(ext[r, EX_ROTOR_MAX])
        for i in range(3):
            per_stride[r, i] = ext[r, i] if ran else math.nan
        for kind in range(viol.shape[1]):
            if viol[r, kind, 0] != 0.0:
                flagged = True
    return code, done, n_rec, j, flagged
