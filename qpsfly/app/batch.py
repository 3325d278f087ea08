"""Plan many origin/destination pairs over one map (``qpsfly batch``), on the Dask runner.

Every pair is the mission with its ``start`` and ``goal`` replaced (WGS84 degrees, metres
AMSL, the mission file's convention), planned by the pipeline over the one map
(:func:`qpsfly.app.pipeline.run_planning`). A pair that cannot be planned (endpoint in
a building or off the map, goal unreachable, too far from the origin) is a row with its
one-line error, never the end of the batch. Rows: :data:`COLUMNS`.

With ``fly``, each planned pair is also flown: a SITL process (:class:`qpsfly.testing.sitl.
SitlProcess`, ``--speedup max``, the mission file, home at the pair's start) flies the plan
in AUTO over UDP loopback (:func:`qpsfly.app.fly.fly`), and its log is judged by the
check registry (:func:`qpsfly.telemetry.check.check_log`) against the plan and the batch's
map. The worker starts that process and writes the log, so it must see the mission file,
its terrain files and the output folder (a LocalCluster, or a shared filesystem).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from qpsfly import __version__
from qpsfly.errors import QpsflyError
from qpsfly.frames import GeoPoint

__all__ = ["COLUMNS", "WINDOW_MARGIN_M", "BatchError", "BatchResult", "BatchSetup", "Pair",
           "build_setup", "load_inputs", "map_around", "plan_pairs", "read_pairs",
           "run_batch"]

#: The origin may be at most this far from an endpoint, m (the mission file's rule).
MAX_ORIGIN_DISTANCE_M = 50_000.0
#: Of a map.tif, a flight is measured against the ground this far around its plan, metres
#: (a flight further off than that broke its tracking bound long before).
WINDOW_MARGIN_M = 100.0


class BatchError(QpsflyError):
    """A pairs file or a batch request that cannot be used."""


@dataclass(frozen=True)
class Pair:
    """One origin/destination pair.

    Attributes
    ----------
    index : int
        Row of the pairs file (0-based, data rows only).
    name : str
    start, goal : GeoPoint
        WGS84 degrees, altitude m AMSL.
    """

    index: int
    name: str
    start: GeoPoint
    goal: GeoPoint


#: Parquet columns of a batch row (name, type).
COLUMNS: tuple[tuple[str, str], ...] = (
    ("pair_index", "int64"), ("name", "string"),
    ("start_lat", "float64"), ("start_lon", "float64"), ("start_alt_m", "float64"),
    ("goal_lat", "float64"), ("goal_lon", "float64"), ("goal_alt_m", "float64"),
    ("ok", "bool"), ("error", "string"), ("plan_wall_s", "float64"),
    ("path_length_m", "float64"), ("duration_s", "float64"), ("n_waypoints", "int64"),
    ("expansions", "int64"), ("trajectory", "string"),
    ("fly_status", "string"), ("check_verdict", "string"), ("check_failed", "string"),
    ("fly_wall_s", "float64"), ("log", "string"),
    ("mission_hash", "string"), ("qpsfly_version", "string"), ("task_wall_s", "float64"),
)

_CSV_COLUMNS = ("start_lat", "start_lon", "start_alt", "goal_lat", "goal_lon", "goal_alt")


def _point(values: Sequence[Any], where: str) -> GeoPoint:
    try:
        lat, lon, alt = (float(v) for v in values)
    except (TypeError, ValueError):
        raise BatchError(f"{where}: expected three numbers lat, lon, alt (m AMSL), got "
                         f"{list(values) if isinstance(values, (list, tuple)) else values!r}"
                         ) from None
    if not all(math.isfinite(v) for v in (lat, lon, alt)):
        raise BatchError(f"{where}: coordinates must be finite")
    try:
        return GeoPoint(lat, lon, alt)
    except QpsflyError as exc:
        raise BatchError(f"{where}: {exc}") from None


def read_pairs(path: str | Path) -> list[Pair]:
    """The pairs of a CSV (header ``start_lat,start_lon,start_alt,goal_lat,goal_lon,
    goal_alt[,name]``) or TOML (``[[pair]]`` with ``start``, ``goal`` = [lat, lon, alt] and
    an optional ``name``) file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise BatchError(f"{path}: cannot read ({exc.strerror or exc})") from None
    pairs: list[Pair] = []
    if path.suffix.lower() == ".toml":
        if sys.version_info >= (3, 11):
            import tomllib
        else:  # pragma: no cover
            import tomli as tomllib
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise BatchError(f"{path}: not TOML ({exc})") from None
        tables = doc.get("pair")
        if not isinstance(tables, list) or not tables:
            raise BatchError(f"{path}: expected [[pair]] tables with start and goal")
        for k, t in enumerate(tables):
            where = f"{path}: pair {k + 1}"
            if not isinstance(t, dict) or "start" not in t or "goal" not in t:
                raise BatchError(f"{where}: needs start = [lat, lon, alt] and goal = [...]")
            pairs.append(Pair(k, str(t.get("name", f"pair{k}")),
                              _point(t["start"], f"{where} start"),
                              _point(t["goal"], f"{where} goal")))
        return pairs
    if path.suffix.lower() != ".csv":
        raise BatchError(f"{path}: expected a .csv or .toml pairs file")
    rows = csv.DictReader(text.splitlines())
    missing = [c for c in _CSV_COLUMNS if c not in (rows.fieldnames or [])]
    if missing:
        raise BatchError(f"{path}: missing columns {', '.join(missing)} (header "
                         f"{','.join(_CSV_COLUMNS)}[,name])")
    for k, row in enumerate(rows):
        where = f"{path}:{k + 2}"
        name = (row.get("name") or "").strip() or f"pair{k}"
        pairs.append(Pair(k, name, _point([row[c] for c in _CSV_COLUMNS[:3]], where),
                          _point([row[c] for c in _CSV_COLUMNS[3:]], where)))
    if not pairs:
        raise BatchError(f"{path}: no pairs")
    return pairs


@dataclass(frozen=True)
class BatchSetup:
    """What a worker needs: the mission settings, the map, the pairs (shipped once).

    Attributes
    ----------
    mission : qpsfly.mission.Mission
    elevation_map : qpsfly.terrain.ElevationMap or qpsfly.terrain.tiled.TiledMap
        In memory (map.npz, or built from the mission's LIDAR), or a map.tif read lazily.
    pairs : tuple of Pair
    mission_hash : str
        Digest of the mission settings, the map and the pairs (16 hex digits).
    fly : bool
        Also fly each planned pair in the SITL and check its log.
    mission_path : Path or None
        The mission file the SITL flies with (absolute; needed with ``fly``).
    flights_dir : Path or None
        Where the flights' logs go (absolute; needed with ``fly``).
    """

    mission: Any
    elevation_map: Any
    pairs: tuple[Pair, ...]
    mission_hash: str
    fly: bool = False
    mission_path: Path | None = None
    flights_dir: Path | None = None

    @property
    def key(self) -> str:
        return f"{self.mission_hash}-v{__version__}" + ("-fly" if self.fly else "")


def load_inputs(first: Path, settings: Path | None, map_path: Path | None, progress=None):
    """(mission, map, mission file or None) of ``qpsfly batch MAP_OR_MISSION``: a mission
    TOML (its map built once unless ``map_path``; a mission whose terrain is one map.tif
    reads it lazily) or a map.npz / map.tif (with ``settings``, a mission, or the defaults
    of every section around the map's origin). A map.tif is read tile by tile, in a
    corridor around each pair (:class:`qpsfly.terrain.tiled.TiledMap`)."""
    from qpsfly.mission import Mission, load_mission
    from qpsfly.terrain.tiled import is_tiled_path, load_map

    if Path(first).suffix.lower() == ".npz" or is_tiled_path(first):
        if map_path is not None:
            raise BatchError("give the map once: as MAP_OR_MISSION or as --map")
        elevation_map = load_map(first)
        if settings is not None:
            return load_mission(settings), elevation_map, Path(settings)
        origin = (elevation_map.meta or {}).get("origin")
        try:
            geo = GeoPoint(*(float(v) for v in origin))
        except (TypeError, ValueError, QpsflyError):
            raise BatchError(f"{first}: the map's meta has no origin [lat, lon, alt]") \
                from None
        return (Mission(name=Path(first).stem, origin=geo, start=geo, goal=geo), elevation_map,
                None)
    if settings is not None:
        raise BatchError("--mission goes with a map.npz or map.tif; MAP_OR_MISSION is a "
                         "mission already")
    mission = load_mission(first)
    if map_path is not None:
        return mission, load_map(map_path), Path(first)
    files = mission.terrain.files
    if len(files) == 1 and is_tiled_path(files[0]):
        return mission, load_map(files[0]), Path(first)
    from qpsfly.terrain import build_mission_map

    return mission, build_mission_map(mission, progress=progress), Path(first)


def _hash_map(h, elevation_map) -> None:
    """Feed what the plans depend on of a map into ``h``: the layers of a map.npz, the file
    of a map.tif (M_E and M_E' follow from M and the mission's clearance)."""
    import numpy as np

    from qpsfly.terrain.tiled import TiledMap

    if isinstance(elevation_map, TiledMap):
        with open(elevation_map.path, "rb") as f:
            while block := f.read(1 << 22):
                h.update(block)
        h.update(f"{elevation_map.i0},{elevation_map.j0},{elevation_map.resolution!r}"
                 .encode())
        return
    for layer in ("elevation", "expanded"):
        h.update(np.ascontiguousarray(getattr(elevation_map, layer), dtype="<f4").tobytes())
    h.update(f"{elevation_map.i0},{elevation_map.j0},{elevation_map.resolution!r},"
             f"{elevation_map.clearance!r}".encode())


def build_setup(mission, elevation_map, pairs: Sequence[Pair], *, fly: bool = False,
                mission_path: Path | None = None, out_dir: Path | None = None) -> BatchSetup:
    """The batch's setup and its hash (mission settings, map layers, pairs).

    ``fly`` needs ``mission_path`` (the SITL's ``--mission``) and ``out_dir`` (the logs go
    to ``out_dir/flights``).
    """
    if fly and (mission_path is None or out_dir is None):
        raise BatchError("--fly needs the mission file (MAP_OR_MISSION or --mission)")
    import json

    doc = mission.to_dict()
    for k in ("source", "start", "goal", "name"):
        doc.pop(k, None)
    h = hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode())
    _hash_map(h, elevation_map)
    h.update(json.dumps([[p.name, p.start.as_tuple(), p.goal.as_tuple()] for p in pairs])
             .encode())
    return BatchSetup(mission, elevation_map, tuple(pairs), h.hexdigest()[:16], fly=bool(fly),
                      mission_path=Path(mission_path).resolve() if fly else None,
                      flights_dir=(Path(out_dir) / "flights").resolve() if fly else None)


def _plan_one(setup: BatchSetup, pair: Pair) -> dict:
    row: dict[str, Any] = {
        "pair_index": pair.index, "name": pair.name,
        "start_lat": pair.start.lat_deg, "start_lon": pair.start.lon_deg,
        "start_alt_m": pair.start.alt_m, "goal_lat": pair.goal.lat_deg,
        "goal_lon": pair.goal.lon_deg, "goal_alt_m": pair.goal.alt_m,
        "ok": False, "error": None, "plan_wall_s": math.nan, "path_length_m": math.nan,
        "duration_s": math.nan, "n_waypoints": None, "expansions": None, "trajectory": None,
        "fly_status": None, "check_verdict": None, "check_failed": None,
        "fly_wall_s": math.nan, "log": None,
        "mission_hash": setup.mission_hash, "qpsfly_version": __version__,
    }
    from qpsfly.app.pipeline import run_planning

    mission = dataclasses.replace(setup.mission, start=pair.start, goal=pair.goal,
                                  name=f"{setup.mission.name}/{pair.name}")
    t0 = time.perf_counter()
    try:
        for what, point in (("start", pair.start), ("goal", pair.goal)):
            east, north, _ = mission.frame.to_enu(point)
            if not math.hypot(east, north) <= MAX_ORIGIN_DISTANCE_M:
                raise BatchError(f"{what} is {math.hypot(east, north) / 1000:.1f} km from the "
                                 f"mission origin (at most {MAX_ORIGIN_DISTANCE_M / 1000:g} "
                                 "km)")
        plan = run_planning(mission, elevation_map=setup.elevation_map, workers=1).plan
    except QpsflyError as exc:
        row["error"] = (str(exc).splitlines() or [type(exc).__name__])[0]
        row["plan_wall_s"] = time.perf_counter() - t0
        return row
    row.update(ok=True, plan_wall_s=time.perf_counter() - t0,
               path_length_m=plan.path_length_m, duration_s=plan.total_time_s,
               n_waypoints=plan.n_waypoints, expansions=int(plan.expansions),
               trajectory=plan.trajectory.value)
    if setup.fly:
        row.update(_fly_and_check(setup, pair, plan))
    return row


def _fly_and_check(setup: BatchSetup, pair: Pair, plan) -> dict:
    """Fly ``plan`` in a SITL process at --speedup max, in AUTO, and check its log."""
    from qpsfly.app.fly import FlyMode, fly
    from qpsfly.mavlink.link import MavlinkLink
    from qpsfly.telemetry import open_log
    from qpsfly.telemetry.check import TerrainBoxes, check_log
    from qpsfly.testing.sitl import SitlProcess

    t0 = time.perf_counter()
    log_path = setup.flights_dir / f"pair-{pair.index:05d}.mcap"
    out: dict[str, Any] = {"log": str(log_path)}
    try:
        setup.flights_dir.mkdir(parents=True, exist_ok=True)
        vehicle = SitlProcess(mission=setup.mission_path, home=pair.start, log_path=log_path,
                              speedup="max")
        try:
            vehicle.launch()
            link = MavlinkLink(vehicle.url)
            try:
                link.open()
                link.wait_vehicle(10.0)
                result = fly(link, plan, mode=FlyMode.AUTO, progress=False)
            finally:
                link.close()
        finally:
            vehicle.stop()
        out["fly_status"] = result.status.value
        report = check_log(open_log(log_path), plan=plan,
                           terrain=TerrainBoxes.from_map(
                               map_around(setup.elevation_map, setup.mission, plan),
                               "batch map"))
        out["check_verdict"] = report.verdict.value
        out["check_failed"] = "; ".join(r.name for r in report.failed_rows) or None
    except QpsflyError as exc:
        out["fly_status"] = out.get("fly_status") or "error"
        out["check_failed"] = (str(exc).splitlines() or [type(exc).__name__])[0]
    except OSError as exc:
        out["fly_status"] = "error"
        out["check_failed"] = f"{log_path}: {exc.strerror or exc}"
    out["fly_wall_s"] = time.perf_counter() - t0
    return out


def map_around(elevation_map, mission, plan):
    """The map a flight of ``plan`` is measured against: a map.tif's window within
    WINDOW_MARGIN_M of the plan (in memory), any other map as it is."""
    from qpsfly.terrain.tiled import TiledMap

    if isinstance(elevation_map, TiledMap):
        return elevation_map.layers(mission.safety.clearance_m).crop_around(
            plan.positions_enu, margin_m=WINDOW_MARGIN_M)
    return elevation_map


def plan_pairs(setup: BatchSetup, indices: Sequence[int]) -> list[dict]:
    """Plan the pairs ``indices`` one after the other (one Dask task); their rows."""
    t0 = time.perf_counter()
    rows = [_plan_one(setup, setup.pairs[int(i)]) for i in indices]
    wall = time.perf_counter() - t0
    for r in rows:
        r["task_wall_s"] = wall
    return rows


@dataclass(frozen=True)
class BatchResult:
    """Rows of every pair (by index), how many were planned now and before, the table."""

    rows: list
    planned: int
    skipped: int
    table: Path


def run_batch(setup: BatchSetup, out_dir: Path, *, workers: int | None = None,
              scheduler: str | None = None, chunk: int | None = None,
              connect_timeout_s: float = 5.0,
              progress: Callable[[str, float], None] | None = None) -> BatchResult:
    """Plan the pairs ``out_dir`` does not hold yet on Dask; write ``out_dir/batch.parquet``."""
    from qpsfly.app.distributed import ChunkStore, chunk_size_for, dask_client, run_chunks
    from qpsfly.app.distributed import write_table as write

    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BatchError(f"{out_dir}: cannot create ({exc.strerror or exc})") from None
    store = ChunkStore(out_dir / "runs", setup.key, COLUMNS, index_column="pair_index")
    n = len(setup.pairs)
    done = store.finished() & set(range(n))
    todo = [i for i in range(n) if i not in done]
    report = progress or (lambda stage, fraction: None)
    if todo:
        count = [len(done)]
        report(f"batch {count[0]}/{n} pairs", count[0] / n)

        def on_rows(rows: list) -> None:
            store.write(rows)
            count[0] += len(rows)
            report(f"batch {count[0]}/{n} pairs", count[0] / n)

        with dask_client(workers, scheduler, connect_timeout_s=connect_timeout_s) as client:
            size = chunk_size_for(len(todo), max(1, len(client.nthreads())), chunk)
            run_chunks(client, plan_pairs, setup, todo, size, on_rows)
    rows = store.read(range(n))
    table = write(out_dir / "batch.parquet", rows, store.schema)
    return BatchResult(rows, len(todo), len(done), table)
