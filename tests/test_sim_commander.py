"""sim.commander on its own, then through a Vehicle: modes, arming and the GCS failsafe
with a fake wall clock and sim time passed in, no sockets."""

from __future__ import annotations

import pytest
from test_sim_support import Wire, make_vehicle, square_items

from qpsfly.protocol.enums import CopterMode as Mode
from qpsfly.protocol.enums import LandedState, MavResult, MissionState, mavlink
from sim.commander import Commander, Failsafe, Outcome


def test_outcome_is_typed_and_unpacks_like_the_former_tuple():
    o = Outcome(MavResult.FAILED, "no mission to fly")
    assert not o.accepted and o.result == mavlink.MAV_RESULT_FAILED
    result, text = o
    assert (result, text) == (MavResult.FAILED, "no mission to fly") and o[0] == result
    assert Outcome(MavResult.ACCEPTED).accepted


def test_mode_requests():
    c = Commander()
    assert c.mode == Mode.STABILIZE
    outcome, new = c.mode_request(77, has_mission=True)
    assert outcome.result == MavResult.DENIED and new is None and "77" in outcome.text
    outcome, new = c.mode_request(mavlink.COPTER_MODE_AUTO, has_mission=False)
    assert outcome.result == MavResult.FAILED and new is None
    outcome, new = c.mode_request(mavlink.COPTER_MODE_AUTO, has_mission=True)
    assert outcome.accepted and new == Mode.AUTO
    assert c.mode == Mode.STABILIZE  # a request changes nothing by itself
    assert c.enter(Mode.GUIDED) and not c.enter(Mode.GUIDED) and c.mode == Mode.GUIDED


@pytest.mark.parametrize("mode, has_mission, on_ground, why", [
    (Mode.RTL, True, True, "Mode RTL not armable"),
    (Mode.LAND, True, True, "Mode LAND not armable"),
    (Mode.AUTO, False, True, "AUTO needs a mission"),
    (Mode.GUIDED, False, False, "not landed"),
    (Mode.STABILIZE, False, True, None),
    (Mode.AUTO, True, True, None),
])
def test_prearm_checks(mode, has_mission, on_ground, why):
    c = Commander()
    c.enter(mode)
    assert c.prearm_failure(has_mission, on_ground) == why
    outcome = c.arm_request(False, has_mission, on_ground)
    assert outcome.accepted == (why is None)
    if why is not None:
        assert outcome == Outcome(MavResult.FAILED, why)
    assert c.arm_request(True, has_mission, on_ground).accepted  # already armed


def test_disarm_in_the_air_needs_force():
    assert Commander.disarm_request(True, on_ground=False, force=False) == Outcome(
        MavResult.FAILED, "in air")
    assert Commander.disarm_request(True, on_ground=False, force=True).accepted
    assert Commander.disarm_request(True, on_ground=True, force=False).accepted


def test_gcs_failsafe_counts_wall_time_then_lands_after_sim_time():
    c = Commander(gcs_timeout_s=1.5, failsafe_loiter_s=1.0)
    c.enter(Mode.AUTO)
    assert c.gcs_lost(t_s=10.0, wall_s=100.0, armed=True) is None  # no GCS seen yet
    c.gcs_heartbeat(100.0)
    assert c.gcs_lost(10.0, 101.5, True) is None  # exactly the timeout: not yet
    assert c.gcs_lost(10.0, 101.6, False) is None  # disarmed
    lost = c.gcs_lost(10.0, 101.6, True)
    assert lost == Failsafe("GCS heartbeat lost: LOITER then LAND", Mode.LOITER)
    assert c.critical
    c.enter(Mode.LOITER)
    assert c.failsafe_land(10.99, True) is None
    assert c.failsafe_land(11.0, True) == Failsafe("GCS failsafe: LAND", Mode.LAND)
    assert not c.critical and c.failsafe_land(12.0, True) is None
    # a mode change or a disarm during the LOITER cancels the LAND
    for mode, armed in ((Mode.GUIDED, True), (Mode.LOITER, False)):
        c = Commander(gcs_timeout_s=1.5, failsafe_loiter_s=1.0)
        c.enter(Mode.GUIDED)
        c.gcs_heartbeat(0.0)
        assert c.gcs_lost(0.0, 2.0, True) is not None
        c.enter(mode)
        assert c.failsafe_land(5.0, armed) is None and not c.critical
    off = Commander(gcs_timeout_s=0.0)
    off.enter(Mode.AUTO)
    off.gcs_heartbeat(0.0)
    assert off.gcs_lost(0.0, 1e6, True) is None  # 0 = off
    stabilize = Commander(gcs_timeout_s=1.0)
    stabilize.gcs_heartbeat(0.0)
    assert stabilize.gcs_lost(0.0, 10.0, True) is None  # only AUTO and GUIDED


# -- through the Vehicle --------------------------------------------------------------------------

def test_arming_is_refused_with_a_prearm_text():
    v = make_vehicle()
    assert v.set_mode(Mode.LAND).accepted
    outcome = v.arm()
    assert outcome.result == MavResult.FAILED and not v.armed
    _, events = v.drain()
    assert any(e.name == "statustext" and e.text.startswith("PreArm") for e in events)
    assert v.set_mode(77).result == MavResult.DENIED and v.mode == Mode.LAND
    assert v.set_mode(Mode.AUTO).result == MavResult.FAILED  # no mission
    snap = v.snapshot()
    assert not snap.sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK


def _gcs_heartbeat():
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                             0, 0, 0, 3)


def test_gcs_failsafe_loiters_then_lands_and_disarms():
    """Heartbeats stop on the long leg: LOITER after 1.5 s of wall time, LAND 1 s of sim
    time later, touchdown and disarm (the wall clock runs at the sim rate here)."""
    v = make_vehicle(gcs_timeout_s=1.5, failsafe_loiter_s=1.0)
    wire = Wire(v)
    assert wire.upload(square_items(v, [[0, 0, 0], [0, 0, 3], [30, 0, 3]], [0, 3, 30])) == 0
    wire.send(_gcs_heartbeat(), 0.0)
    assert v.arm().accepted and v.set_mode(Mode.AUTO).accepted
    wall = 0.0
    while v.mission_seq < 4:  # climbed, on the long leg
        wall += 0.02
        wire.send(_gcs_heartbeat(), wall)
        v.step(20, wall)
    assert v.mode == Mode.AUTO and v.t_s < 5.0
    last_hb = wall
    v.drain()
    texts = []
    while v.armed and v.t_s < 60.0:
        wall += 0.02
        v.step(20, wall)
        _, events = v.drain()
        texts += [(e.text, wall, v.t_s) for e in events if e.name == "statustext"]
        assert v.commander.critical == (v.mode == Mode.LOITER)
    lost = next(x for x in texts if x[0].startswith("GCS heartbeat lost"))
    assert 1.5 < lost[1] - last_hb <= 1.52  # 1.5 s of wall time
    names = [t for t, _, _ in texts]
    i_loiter, i_land = names.index("Mode LOITER"), names.index("Mode LAND")
    assert i_loiter < i_land
    assert texts[i_land][2] - texts[i_loiter][2] == pytest.approx(1.0, abs=0.021)  # sim s
    assert not v.armed and v.mode == Mode.LAND
    assert v.landed_state() == LandedState.ON_GROUND
    assert v.mission_state == MissionState.PAUSED
    hb = v.heartbeat()
    assert hb.custom_mode == mavlink.COPTER_MODE_LAND
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_the_current_mode_again_is_accepted_and_changes_nothing():
    c = Commander()
    c.enter(Mode.AUTO)
    outcome, new = c.mode_request(mavlink.COPTER_MODE_AUTO, has_mission=True)
    assert outcome.accepted and new is None  # nothing to do
    outcome, new = c.mode_request(mavlink.COPTER_MODE_GUIDED, has_mission=True)
    assert outcome.accepted and new == Mode.GUIDED
    outcome, new = c.mode_request(99, has_mission=True)
    assert outcome.result == MavResult.DENIED and new is None


@pytest.mark.parametrize("mode", [Mode.LOITER, Mode.LAND, Mode.RTL, Mode.GUIDED])
def test_repeating_a_flying_mode_keeps_its_reference(mode):
    """LOITER's brake, LAND's descent, RTL's return and GUIDED's hold are not restarted."""
    v = make_vehicle()
    wire = Wire(v)
    assert v.set_mode(Mode.GUIDED).accepted and v.arm().accepted
    assert v.takeoff(4.0).accepted
    while v.t_s < 3.0:
        v.step(20, v.t_s)
    v.set_mode(mode)
    v.step(20, v.t_s)
    reference, n_events = v.sim.reference, len(v.drain()[1])
    for _ in range(3):
        ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, int(mode))
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        v.step(20, v.t_s)
    assert v.sim.reference is reference and v.mode == mode
    assert not [e for e in wire.events if e.name in ("mode", "offboard_end")]
    assert n_events >= 1
