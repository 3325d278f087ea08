"""The live Foxglove view (``qpsfly sitl --foxglove``, :mod:`qpsfly.telemetry.live`).

One real SITL process (``--speedup max``, a small mission with a LIDAR tile, ``--log``,
``--foxglove 0``) flies an AUTO mission from a raw pymavlink GCS over UDP while a real
WebSocket client (the ``websockets`` package) speaks Foxglove's WebSocket protocol to it:
it subscribes to every advertised channel and decodes what arrives. The tests compare that
with the schemas the server advertised and with the MCAP log of the same flight; the
layout file's topics are checked against that log.
"""

from __future__ import annotations

import json
import re
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from jsonschema import Draft202012Validator
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_sitl_support import REPO, RawGcs, free_udp_port, start_sitl_process, stop_process
from websockets.sync.client import connect

from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.plan import Plan
from qpsfly.protocol.mission_items import plan_to_items
from qpsfly.telemetry.live import EVENT_TOPICS, LiveView, LiveViewError
from qpsfly.telemetry.schemas import SCHEMAS, TOPIC_SCHEMA

LAYOUT = REPO / "sim" / "foxglove-layout.json"
#: foxglove-sdk 0.30 serves the protocol under its new name; older servers under the old one
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MAX_RATE_HZ = 50.0
_URL = re.compile(r"Foxglove live view on (ws://127\.0\.0\.1:\d+)")


@dataclass
class WsClient:
    """A Foxglove WebSocket client in a thread: subscribes to every channel advertised."""

    url: str
    channels: dict[int, dict] = field(default_factory=dict)  # channel id -> advertisement
    messages: list[tuple[float, int, int, bytes]] = field(default_factory=list)
    subprotocol: str | None = None
    server_info: dict | None = None
    opened_at: float = 0.0  # wall (monotonic) s, before the first subscription
    closed_at: float = 0.0  # wall s, after the last message
    error: str = ""  # what ended the receiving thread, if not the close

    def start(self) -> WsClient:
        self._subs: dict[int, int] = {}  # subscription id -> channel id
        self._open = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        assert self._open.wait(10), f"no connection to {self.url}"
        return self

    def _run(self) -> None:
        with connect(self.url, subprotocols=SUBPROTOCOLS, max_size=None) as ws:
            self._ws = ws
            self.opened_at = time.monotonic()
            self.subprotocol = ws.subprotocol
            self._open.set()
            try:
                for frame in ws:
                    wall = time.monotonic()
                    if isinstance(frame, str):
                        self._control(json.loads(frame))
                    elif frame[0] == 0x01:  # Message Data: sub id u32, log time u64, payload
                        sub, log_time = struct.unpack_from("<IQ", frame, 1)
                        self.messages.append((wall, self._subs[sub], log_time,
                                              bytes(frame[13:])))
            except Exception as exc:  # noqa: BLE001 - the connection closing ends the thread
                self.error = repr(exc)
                return

    def _control(self, msg: dict) -> None:
        if msg["op"] == "serverInfo":
            self.server_info = msg
        elif msg["op"] == "advertise":
            subs = []
            for ch in msg["channels"]:
                self.channels[ch["id"]] = ch
                sub_id = len(self._subs) + 1
                self._subs[sub_id] = ch["id"]
                subs.append({"id": sub_id, "channelId": ch["id"]})
            self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def topic_of(self, channel_id: int) -> str:
        return self.channels[channel_id]["topic"]

    def on(self, topic: str) -> list[tuple[float, int, dict]]:
        """(wall s, log time ns, decoded message) of every message received on ``topic``."""
        return [(w, t, json.loads(data)) for w, cid, t, data in list(self.messages)
                if self.topic_of(cid) == topic]

    def wait_for(self, topic: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.on(topic):
                return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        self._ws.close()
        self._thread.join(timeout=5)
        self.closed_at = time.monotonic()


def _write_tile(path: Path, frame: LocalFrame, ground_m: float) -> None:
    """A flat 120 m x 120 m LAS 1.4 tile (UTM 12N) at ``ground_m`` AMSL with one box."""
    import laspy

    e0, n0 = frame.origin_utm
    xs, ys = np.meshgrid(np.arange(-60, 60, 0.5), np.arange(-60, 60, 0.5))
    zs = np.full(xs.shape, ground_m)
    zs[(np.abs(xs - 20) < 4) & (np.abs(ys) < 4)] += 6.0
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = [0.01, 0.01, 0.01]
    header.offsets = [e0, n0, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = xs.ravel() + e0, ys.ravel() + n0, zs.ravel()
    las.write(path)


@dataclass
class Flight:
    client: WsClient
    log: Path
    rc: int
    stderr: str
    flight_wall_s: tuple[float, float]  # wall window of the AUTO flight (monotonic)


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Flight:
    tmp = tmp_path_factory.mktemp("live")
    origin = GeoPoint(32.2318344, -110.9543101, 0.0)
    frame = LocalFrame(origin)
    start = frame.to_geo([-10.0, -10.0, 753.0])
    goal = frame.to_geo([0.0, 0.0, 759.0])
    _write_tile(tmp / "tile.las", frame, 745.0)
    (tmp / "m.toml").write_text(
        "[mission]\nname = \"live\"\n"
        f"origin = [{origin.lat_deg}, {origin.lon_deg}, 0.0]\n"
        f"start = [{start.lat_deg}, {start.lon_deg}, 753.0]\n"
        f"goal = [{goal.lat_deg}, {goal.lon_deg}, 759.0]\n"
        "[terrain]\nfiles = [\"tile.las\"]\ncrs = \"EPSG:32612\"\nmargin = 20.0\n")
    port = free_udp_port()
    gcs = RawGcs(port, target_system=46)
    log = tmp / "live.mcap"
    proc = start_sitl_process(port, "--sysid", "46", "--speedup", "max", "--mission",
                              str(tmp / "m.toml"), "--log", str(log), "--foxglove", "0")
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")),
                              daemon=True)
    reader.start()
    client = None
    try:
        deadline = time.monotonic() + 90
        url = None
        while url is None and time.monotonic() < deadline and proc.poll() is None:
            url = next((m.group(1) for m in map(_URL.search, list(lines)) if m), None)
            time.sleep(0.05)
        assert url is not None, "".join(lines)
        client = WsClient(url).start()
        # the subscription is live once samples arrive: every event from here on counts
        assert client.wait_for("/vehicle/state", 20), client.channels
        gcs.wait_heartbeat(30)
        gcs.start_heartbeats()
        h = frame.to_enu(start)
        pos = h + np.array([[0, 0, 0], [0, 0, 5], [10, 0, 5], [10, 10, 6]], float)
        plan = Plan(origin=origin, positions_enu=pos, arrival_times_s=[0, 4, 9, 14])
        t0 = time.monotonic()
        assert gcs.upload(plan_to_items(plan)) == 0
        assert gcs.arm().result == 0
        assert gcs.set_mode(mavlink.COPTER_MODE_AUTO).result == 0
        assert gcs.recv_sim("MISSION_CURRENT", 40.0, lambda m: m.mission_state == 5)
        t1 = time.monotonic()
        # a GCS heartbeat after the subscription to /mavlink/in/HEARTBEAT (advertised at the
        # first one) has gone through; then the last messages on their way
        assert client.wait_for("/mavlink/in/HEARTBEAT", 60), (
            client.error, {t: len(client.on(t)) for t in sorted(
                c["topic"] for c in client.channels.values())}, "".join(lines)[-1500:])
        time.sleep(0.5)
    finally:
        gcs.close()
        proc.stderr = None  # read by the thread above; stop_process must not read it too
        rc, _ = stop_process(proc)
        reader.join(timeout=5)
        if client is not None:
            client.close()
    return Flight(client, log, rc, "".join(lines), (t0, t1))


def test_advertises_the_log_topics_with_its_schemas(flight):
    assert flight.rc == 0, flight.stderr
    assert flight.client.subprotocol in SUBPROTOCOLS
    advertised = {ch["topic"]: ch for ch in flight.client.channels.values()}
    for topic, schema_name in TOPIC_SCHEMA.items():
        ch = advertised[topic]
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        assert ch["schemaName"] == schema_name
        assert json.loads(ch["schema"]) == SCHEMAS[schema_name]
    # the MAVLink topics are advertised at their first message
    assert "/mavlink/out/HEARTBEAT" in advertised and "/mavlink/in/COMMAND_LONG" in advertised
    assert advertised["/mavlink/in/COMMAND_LONG"]["schemaName"] == "mavlink.COMMAND_LONG"


def test_every_message_validates_against_its_advertised_schema(flight):
    validators = {cid: Draft202012Validator(json.loads(ch["schema"]))
                  for cid, ch in flight.client.channels.items()}
    topics = set()
    for _, cid, log_time, data in flight.client.messages:
        doc = json.loads(data)
        errors = list(validators[cid].iter_errors(doc))
        assert not errors, (flight.client.topic_of(cid), errors[0].message)
        if "timestamp" in doc:  # log time = the message's sim-time stamp, as in the log
            assert log_time == doc["timestamp"]["sec"] * 10**9 + doc["timestamp"]["nsec"]
        topics.add(flight.client.topic_of(cid))
    for topic in ("/vehicle/state", "/setpoint/state", "/control/tracking_error",
                  "/actuators/rotor_speeds", "/safety/extrema", "/vehicle/pose", "/tf",
                  "/vehicle/gps", "/mission/events", "/mission/plan", "/log",
                  "/terrain/grid", "/mavlink/out/ATTITUDE", "/mavlink/in/HEARTBEAT"):
        assert topic in topics, topic


def test_the_live_messages_are_the_logged_ones(flight):
    from qpsfly.telemetry import open_log

    data = open_log(flight.log)
    logged = data.topic("/vehicle/state")
    index = {int(t): k for k, t in enumerate(logged.t_ns)}
    live = flight.client.on("/vehicle/state")
    assert len(live) > 20
    for _, t, msg in live:
        k = index[t]  # every live sample is a logged sample (same sim time) ...
        # ... with the same values (the log's fixed 1e-9 m format vs the view's %.12g)
        assert np.allclose(msg["position_m"], logged.field("position_m")[k], atol=1e-8)
    (grid_t, grid), = [(t, m) for _, t, m in flight.client.on("/terrain/grid")][:1]
    logged_grid = data.topic("/terrain/grid")
    assert grid_t == int(logged_grid.t_ns[0]) and grid["column_count"] > 0


def _at_most_rate(walls: list[float], since: float, until: float) -> bool:
    """True when ``walls`` (arrival times) fit MAX_RATE_HZ sends between since and until.

    Sends are >= 1/MAX_RATE_HZ apart and arrive after they are sent: whatever the loopback
    bunches, n sends in [since, until] need n <= MAX_RATE_HZ (until - since) + 1.
    """
    return len(walls) <= MAX_RATE_HZ * (until - since) + 1


def test_each_topic_at_most_50_hz_of_wall_time(flight):
    from qpsfly.telemetry import open_log

    counts: dict[str, list[float]] = {}
    for wall, cid, _, _ in flight.client.messages:
        counts.setdefault(flight.client.topic_of(cid), []).append(wall)
    opened, closed = flight.client.opened_at, flight.client.closed_at
    for topic, walls in counts.items():
        if topic not in EVENT_TOPICS:
            assert _at_most_rate(walls, opened, closed), (topic, len(walls), closed - opened)
    # --speedup max runs far faster than real time: the log has many more samples than the
    # view was sent, and the view still saw the flight at >= 10 Hz of wall time
    t0, t1 = flight.flight_wall_s
    flown = [w for w in counts["/vehicle/state"] if t0 <= w <= t1]
    logged = open_log(flight.log).topic("/vehicle/state")
    assert len(logged.t_ns) > 4 * len(counts["/vehicle/state"])
    assert len(flown) >= 10 * (t1 - t0), (len(flown), t1 - t0)


def test_events_are_never_dropped(flight):
    from qpsfly.telemetry import open_log

    data = open_log(flight.log)
    live = [(t, m["event"], m["seq"]) for _, t, m in flight.client.on("/mission/events")]
    logged = [(int(e.t_ns), e.event, e.seq) for e in data.events]
    first = live[0][0]
    # the client subscribed before the mission was uploaded: it has all of them since
    assert live == [e for e in logged if e[0] >= first]
    names = [e[1] for e in live]
    assert "mission_start" in names and "mission_complete" in names
    assert [s for _, n, s in live if n == "waypoint_reached"] == [3, 5, 7]  # 1: takeoff
    texts = [m["message"] for _, _, m in flight.client.on("/log")]
    assert "Arming motors" in texts and "Mode AUTO" in texts
    plans = flight.client.on("/mission/plan")
    logged_plan = data.topic("/mission/plan")
    assert [(t, m) for _, t, m in plans] == list(zip(logged_plan.t_ns.tolist(),
                                                      logged_plan.messages))
    assert [w["seq"] for w in plans[-1][2]["waypoints"]] == [3, 5, 7]


def _layout_topics(node) -> set[str]:
    """Every topic a Foxglove layout names: topic keys, topicPath and message paths."""
    out: set[str] = set()
    if isinstance(node, dict):
        for key, value in node.items():
            if key == "topics" and isinstance(value, dict):
                out.update(value)
            out |= _layout_topics(value)
    elif isinstance(node, list):
        for value in node:
            out |= _layout_topics(value)
    elif isinstance(node, str) and node.startswith("/"):
        out.add(re.split(r"[.\[{]", node, maxsplit=1)[0])
    return out


def test_layout_names_only_topics_and_fields_of_a_real_log(flight):
    from qpsfly.telemetry import open_log

    layout = json.loads(LAYOUT.read_text())
    titles = {m.group(1) for m in re.finditer(r'"title": "([^"]+)"', LAYOUT.read_text())}
    assert {"3D path", "rotor speeds (rad/s)", "tracking error (m)"} <= titles
    topics = _layout_topics(layout)
    assert {"/vehicle/pose", "/terrain/grid", "/actuators/rotor_speeds",
            "/control/tracking_error"} <= topics
    data = open_log(flight.log)
    for topic in topics:
        assert data.has_topic(topic), topic
    # each message path's field is a field of the topic's schema
    paths = re.findall(r'"(/[a-z_/]+)\.([a-z_]+)', LAYOUT.read_text())
    assert len(paths) >= 8
    for topic, name in paths:
        assert name in SCHEMAS[TOPIC_SCHEMA[topic]]["properties"], (topic, name)


def test_layout_file_is_the_generated_one():
    import sys

    sys.path.insert(0, str(REPO / "tools"))
    try:
        from foxglove_layout import layout
    finally:
        sys.path.pop(0)
    assert json.loads(LAYOUT.read_text()) == json.loads(layout().to_json())


# -- without a SITL ---------------------------------------------------------------------
def _listening_port() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    return s


def test_port_in_use_is_a_one_line_error(tmp_path, capsys):
    from qpsfly.app.cli import main

    busy = _listening_port()
    port = busy.getsockname()[1]
    log = tmp_path / "never.mcap"
    try:
        rc = main(["sitl", "--out", f"udp:127.0.0.1:{free_udp_port()}", "--duration", "1",
                   "--foxglove", str(port), "--log", str(log)])
        err = capsys.readouterr().err.strip().splitlines()
    finally:
        busy.close()
    assert rc == 2
    assert err[-1] == (f"qpsfly: error: --foxglove {port}: port in use on 127.0.0.1 "
                       "(give another PORT, or 0 for any free one)")
    assert not any("Traceback" in line for line in err)
    assert not log.exists()  # the view starts first: no empty log is left behind


@pytest.mark.parametrize("port", [-1, 65536, True, "8765"])
def test_bad_ports_are_refused(port):
    from sim.config import SitlConfig, SitlError

    with pytest.raises(LiveViewError, match="0..65535"):
        LiveView(port)
    with pytest.raises(SitlError, match="0..65535"):
        SitlConfig(foxglove_port=port)


def test_coalesces_extrema_and_keeps_the_newest_sample():
    """In process: 100 blocks inside one 50 Hz period go out as one message per topic."""
    view = LiveView(0, max_rate_hz=5.0).start()  # 200 ms periods: room for the burst
    try:
        client = WsClient(view.url).start()
        assert _wait(lambda: len(client.channels) >= len(TOPIC_SCHEMA) - 1)
        time.sleep(0.3)  # subscriptions registered
        n = 100
        t = np.arange(1, n + 1, dtype=np.int64) * 20_000_000
        smax = np.linspace(300.0, 320.0, n)
        smax[37] = 399.0  # one peak among the dropped blocks
        err = np.full(n, 0.01)
        err[-1] = np.nan  # a block without extrema does not hide the others'
        view.block_extrema(t[:50], max_rotor_speed_rad_s=smax[:50],
                           min_rotor_speed_rad_s=smax[:50] - 50, max_tracking_error_m=err[:50])
        for k in range(50, n):  # the SITL's way: one block at a time
            view.block_extrema(int(t[k]), max_rotor_speed_rad_s=smax[k],
                               min_rotor_speed_rad_s=smax[k] - 50, max_tracking_error_m=err[k])
        pos = np.zeros((n, 3))
        pos[:, 0] = np.arange(n)
        zeros3 = np.zeros((n, 3))
        view.samples(t, position_m=pos, velocity_m_s=zeros3, euler_rad=zeros3,
                     omega_rad_s=zeros3, thrust_n=np.ones(n), reference=np.zeros((n, 5, 3)),
                     rotor_speed_rad_s=np.zeros((n, 4)), rotor_command_rad_s=np.zeros((n, 4)))
        for k in range(5):
            view.event(int(t[k]), "mode", mode="AUTO", text=str(k))
        assert _wait(lambda: client.on("/safety/extrema") and client.on("/vehicle/state")
                     and len(client.on("/mission/events")) == 5)
        time.sleep(0.5)
    finally:
        view.stop()
        client.close()
    (_, t_ext, ext), = client.on("/safety/extrema")
    assert t_ext == int(t[-1]) and ext["max_rotor_speed_rad_s"] == 399.0
    assert ext["min_rotor_speed_rad_s"] == 250.0 and ext["max_tracking_error_m"] == 0.01
    (_, t_state, state), = client.on("/vehicle/state")
    assert t_state == int(t[-1]) and state["position_m"] == [99, 0, 0]
    assert [m["text"] for _, _, m in client.on("/mission/events")] == ["0", "1", "2", "3", "4"]


def test_a_burst_is_cut_to_the_rate_and_ends_with_the_newest():
    """In process: 2000 publishes in 1 s on one topic; at most 50 Hz reach the client."""
    view = LiveView(0).start()
    try:
        client = WsClient(view.url).start()
        assert _wait(lambda: len(client.channels) >= len(TOPIC_SCHEMA) - 1)
        time.sleep(0.3)  # subscriptions registered
        since = time.monotonic()
        k = 0
        while time.monotonic() - since < 1.0:
            k += 1
            view.publish("/control/tracking_error", k * 1_000_000,
                         {"error_m": [0.0, 0.0, 0.0], "norm_m": float(k)})
            time.sleep(0.0005)
        assert _wait(lambda: any(m["norm_m"] == k
                                 for _, _, m in client.on("/control/tracking_error")))
        until = time.monotonic()
    finally:
        view.stop()
        client.close()
    got = client.on("/control/tracking_error")
    assert k > 500  # the burst was far beyond 50 Hz
    assert 10 <= len(got) and _at_most_rate([w for w, _, _ in got], since, until)
    assert got[-1][1] == k * 1_000_000 and got[-1][2]["norm_m"] == k  # the newest won
    assert view.sent["/control/tracking_error"] == len(got)


def test_publish_refuses_an_unknown_topic_without_schema():
    view = LiveView(0)
    with pytest.raises(LiveViewError, match="not a log topic"):
        view.publish("/nope", 0, {"x": 1})


def _wait(cond, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return False
