"""The embedded default terrain: a synthetic University of Arizona campus as a real LAS file.

No network here, so the campus LIDAR of the paper is generated: a deterministic (seeded
``numpy.random.Generator``) LAS 1.4, point format 6 file with a WKT CRS VLR for
NAD83(2011) / UTM 12N + NAVD88 height (EPSG:6341+5703), read back through the same ingest
as any real tile.

Scene (local ENU of the mission origin (32.2333, -110.9504), metres):

* extent x -470..250, y -270..640 (720 x 910 m) around the paper's start (-368, -162) and
  goal (166, 527);
* ground 735-745 m AMSL with a gentle slope and swell, class 2; a road grid, class 11;
* blocks between the roads carry 1-4 buildings each (class 6), 6-40 m tall, with flat,
  gabled (pitched) or courtyard roofs and rooftop plant on some flat roofs;
* three 32-40 m towers sit across the straight start-goal line, so it is blocked and the
  planner must route; nothing is within 35 m of start or goal; every roof is below
  790 m AMSL, so flying over is possible under 120 m AGL;
* trees (class 5 canopy returns over class 2 last returns, with return_number /
  number_of_returns), ~1.5 pulses per m^2;
* a few noise returns (class 7 far above and below, class 18 high) and withheld returns.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass
from pathlib import Path

import laspy
import numpy as np
from pyproj import CRS, Transformer

from qpsfly.errors import TerrainError
from qpsfly.fileio import atomic_output
from qpsfly.frames import GeoPoint, LocalFrame

__all__ = [
    "CAMPUS",
    "GENERATOR_VERSION",
    "SYNTHETIC_SEED",
    "CampusPoints",
    "generate_campus_points",
    "synthesize",
    "synthesize_campus",
]

#: Default seed; part of the cache file name together with GENERATOR_VERSION.
SYNTHETIC_SEED = 20230101
#: Bump when the scene changes, so cached tiles are regenerated.
GENERATOR_VERSION = 1

CAMPUS_CRS = "EPSG:6341+5703"
_CAMPUS_ORIGIN = GeoPoint(32.2333, -110.9504, 0.0)  # the paper's mission origin


@dataclass(frozen=True)
class CampusLayout:
    """Fixed geometry of the synthetic campus (metres in the mission's local ENU)."""

    origin: GeoPoint = _CAMPUS_ORIGIN
    start_enu: tuple[float, float, float] = (-367.9, -162.2, 753.0)
    goal_enu: tuple[float, float, float] = (166.1, 526.8, 758.0)
    bounds_enu: tuple[float, float, float, float] = (-470.0, -270.0, 250.0, 640.0)
    pulse_density_m2: float = 1.5
    road_width_m: float = 12.0
    block_pitch_x_m: float = 120.0
    block_pitch_y_m: float = 130.0
    keep_clear_m: float = 35.0
    tower_fractions: tuple[float, ...] = (0.3, 0.5, 0.7)


CAMPUS = CampusLayout()


@dataclass(frozen=True)
class Building:
    """An axis-aligned building: footprint, eave height above ground, roof shape."""

    xmin: float
    ymin: float
    xmax: float
    ymax: float
    height_m: float
    roof: str  # "flat" | "gable" | "courtyard"
    ridge_m: float = 0.0  # gable: ridge height above the eaves
    court: tuple[float, float, float, float] | None = None
    plant: tuple[float, float, float, float, float] | None = None  # box + height on roof


@dataclass(frozen=True)
class CampusPoints:
    """Generated returns in local ENU (arrays of shape (n,))."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    classification: np.ndarray  # uint8
    return_number: np.ndarray  # uint8
    number_of_returns: np.ndarray  # uint8
    withheld: np.ndarray  # bool
    intensity: np.ndarray  # uint16
    n_buildings: int
    n_trees: int


def ground_height(x, y) -> np.ndarray:
    """Bare-earth height in metres AMSL: 735-745 m, a gentle slope with a slow swell."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    return (
        740.0
        + 2.5 * (x + 110.0) / 360.0
        + 1.5 * (y - 185.0) / 455.0
        + 0.8 * np.sin(2 * np.pi * x / 310.0) * np.cos(2 * np.pi * y / 420.0)
    )


def _is_road(x, y, layout: CampusLayout) -> np.ndarray:
    bx = np.mod(x - layout.bounds_enu[0], layout.block_pitch_x_m)
    by = np.mod(y - layout.bounds_enu[1], layout.block_pitch_y_m)
    return (bx < layout.road_width_m) | (by < layout.road_width_m)


def _near_endpoints(xmin, ymin, xmax, ymax, layout: CampusLayout, pad: float) -> bool:
    for px, py, _ in (layout.start_enu, layout.goal_enu):
        dx = max(xmin - px, 0.0, px - xmax)
        dy = max(ymin - py, 0.0, py - ymax)
        if np.hypot(dx, dy) < pad:
            return True
    return False


def _buildings(rng: np.random.Generator, layout: CampusLayout) -> list[Building]:
    x0, y0, x1, y1 = layout.bounds_enu
    w = layout.road_width_m
    towers = []
    sx, sy, _ = layout.start_enu
    gx, gy, _ = layout.goal_enu
    for f in layout.tower_fractions:
        px, py = sx + f * (gx - sx), sy + f * (gy - sy)
        towers.append(
            (int((px - x0) // layout.block_pitch_x_m), int((py - y0) // layout.block_pitch_y_m))
        )
    out: list[Building] = []
    nbx = int(np.ceil((x1 - x0) / layout.block_pitch_x_m))
    nby = int(np.ceil((y1 - y0) / layout.block_pitch_y_m))
    for bi in range(nbx):
        for bj in range(nby):
            bxmin = x0 + bi * layout.block_pitch_x_m + w
            bymin = y0 + bj * layout.block_pitch_y_m + w
            bxmax = min(bxmin + layout.block_pitch_x_m - w, x1)
            bymax = min(bymin + layout.block_pitch_y_m - w, y1)
            if bxmax - bxmin < 30 or bymax - bymin < 30:
                continue
            if (bi, bj) in towers:
                # A tower across the start-goal line: the straight flight is blocked.
                out.append(
                    Building(
                        bxmin + 4,
                        bymin + 4,
                        bxmax - 4,
                        bymax - 4,
                        float(rng.uniform(32.0, 40.0)),
                        "flat",
                    )
                )
                continue
            layout_kind = rng.choice(4, p=[0.25, 0.35, 0.3, 0.1])
            if layout_kind == 0:
                lots = [(bxmin, bymin, bxmax, bymax)]
            elif layout_kind == 1:
                if bxmax - bxmin > bymax - bymin:
                    xm = 0.5 * (bxmin + bxmax)
                    lots = [(bxmin, bymin, xm, bymax), (xm, bymin, bxmax, bymax)]
                else:
                    ym = 0.5 * (bymin + bymax)
                    lots = [(bxmin, bymin, bxmax, ym), (bxmin, ym, bxmax, bymax)]
            elif layout_kind == 2:
                xm, ym = 0.5 * (bxmin + bxmax), 0.5 * (bymin + bymax)
                lots = [
                    (bxmin, bymin, xm, ym),
                    (xm, bymin, bxmax, ym),
                    (bxmin, ym, xm, bymax),
                    (xm, ym, bxmax, bymax),
                ]
            else:
                lots = []  # a green: lawns and trees only
            for lx0, ly0, lx1, ly1 in lots:
                if rng.random() < 0.1:
                    continue  # an empty lot (parking, plaza)
                fw = rng.uniform(0.55, 0.85) * (lx1 - lx0 - 8)
                fh = rng.uniform(0.55, 0.85) * (ly1 - ly0 - 8)
                cx = rng.uniform(lx0 + 4 + fw / 2, lx1 - 4 - fw / 2)
                cy = rng.uniform(ly0 + 4 + fh / 2, ly1 - 4 - fh / 2)
                xa, xb, ya, yb = cx - fw / 2, cx + fw / 2, cy - fh / 2, cy + fh / 2
                if _near_endpoints(xa, ya, xb, yb, layout, layout.keep_clear_m):
                    continue
                height = float(np.clip(rng.gamma(2.2, 7.0) + 6.0, 6.0, 38.0))
                roof = str(rng.choice(["flat", "gable", "courtyard"], p=[0.5, 0.3, 0.2]))
                if roof == "courtyard" and min(fw, fh) < 40:
                    roof = "flat"
                if roof == "gable" and height > 20:
                    height = float(rng.uniform(8.0, 20.0))
                ridge = float(rng.uniform(0.25, 0.6) * min(fw, fh) / 2) if roof == "gable" else 0.0
                court = None
                if roof == "courtyard":
                    m = rng.uniform(10.0, 14.0)
                    court = (xa + m, ya + m, xb - m, yb - m)
                plant = None
                if roof == "flat" and rng.random() < 0.5:
                    pw, ph = rng.uniform(4, 10), rng.uniform(4, 10)
                    pcx = rng.uniform(xa + pw, xb - pw) if xb - xa > 2 * pw else cx
                    pcy = rng.uniform(ya + ph, yb - ph) if yb - ya > 2 * ph else cy
                    plant = (
                        pcx - pw / 2,
                        pcy - ph / 2,
                        pcx + pw / 2,
                        pcy + ph / 2,
                        float(rng.uniform(1.5, 3.5)),
                    )
                out.append(Building(xa, ya, xb, yb, height, roof, ridge, court, plant))
    return out


def _roof_height(b: Building, x: np.ndarray, y: np.ndarray, ground: float) -> np.ndarray:
    """Roof height (AMSL) over points inside the outer footprint; NaN where open."""
    z = np.full(x.shape, ground + b.height_m)
    if b.roof == "gable":
        # Ridge along the longer side; linear slopes down to the eaves.
        if b.xmax - b.xmin >= b.ymax - b.ymin:
            half, u = (b.ymax - b.ymin) / 2, np.abs(y - (b.ymin + b.ymax) / 2)
        else:
            half, u = (b.xmax - b.xmin) / 2, np.abs(x - (b.xmin + b.xmax) / 2)
        z += b.ridge_m * (1.0 - u / half)
    if b.court is not None:
        cx0, cy0, cx1, cy1 = b.court
        z[(x >= cx0) & (x < cx1) & (y >= cy0) & (y < cy1)] = np.nan
    if b.plant is not None:
        px0, py0, px1, py1, ph = b.plant
        z[(x >= px0) & (x < px1) & (y >= py0) & (y < py1)] += ph
    return z


def _index_range(sorted_x: np.ndarray, lo: float, hi: float) -> slice:
    return slice(int(np.searchsorted(sorted_x, lo)), int(np.searchsorted(sorted_x, hi)))


def generate_campus_points(
    seed: int = SYNTHETIC_SEED, layout: CampusLayout = CAMPUS
) -> CampusPoints:
    """Generate the campus returns (deterministic in ``seed``), local ENU metres."""
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = layout.bounds_enu
    n = int(rng.poisson(layout.pulse_density_m2 * (x1 - x0) * (y1 - y0)))
    px = np.sort(rng.uniform(x0, x1, n))
    py = rng.uniform(y0, y1, n)
    ground = ground_height(px, py)
    surface = ground.copy()
    cls = np.where(_is_road(px, py, layout), 11, 2).astype(np.uint8)

    buildings = _buildings(rng, layout)
    occupied = np.zeros(n, dtype=bool)
    for b in buildings:
        sl = _index_range(px, b.xmin, b.xmax)
        ys = py[sl]
        inside = (ys >= b.ymin) & (ys < b.ymax)
        idx = np.flatnonzero(inside) + sl.start
        base = float(ground_height((b.xmin + b.xmax) / 2, (b.ymin + b.ymax) / 2))
        roof = _roof_height(b, px[idx], py[idx], base)
        hit = np.isfinite(roof) & (roof > surface[idx])
        surface[idx[hit]] = roof[hit]
        cls[idx[hit]] = 6
        occupied[idx[np.isfinite(roof)]] = True

    # Trees: in open ground, away from roads' centre lines, buildings and the endpoints.
    trees = []
    attempts = 0
    while len(trees) < 450 and attempts < 20000:
        attempts += 1
        tx, ty = rng.uniform(x0, x1), rng.uniform(y0, y1)
        radius = rng.uniform(2.5, 6.0)
        if _near_endpoints(
            tx - radius, ty - radius, tx + radius, ty + radius, layout, layout.keep_clear_m
        ):
            continue
        bx = np.mod(tx - x0, layout.block_pitch_x_m)
        by = np.mod(ty - y0, layout.block_pitch_y_m)
        if (2 < bx < layout.road_width_m - 2) or (2 < by < layout.road_width_m - 2):
            continue
        if any(
            b.xmin - radius < tx < b.xmax + radius
            and b.ymin - radius < ty < b.ymax + radius
            and not (
                b.court
                and b.court[0] + radius < tx < b.court[2] - radius
                and b.court[1] + radius < ty < b.court[3] - radius
            )
            for b in buildings
        ):
            continue
        trees.append((tx, ty, radius, rng.uniform(6.0, 14.0)))

    canopy = np.full(n, np.nan)
    for tx, ty, radius, height in trees:
        sl = _index_range(px, tx - radius, tx + radius)
        d2 = (px[sl] - tx) ** 2 + (py[sl] - ty) ** 2
        inside = d2 < radius**2
        idx = np.flatnonzero(inside) + sl.start
        top = ground[idx] + height * (0.55 + 0.45 * np.sqrt(1.0 - d2[inside] / radius**2))
        canopy[idx] = np.fmax(canopy[idx], top)

    # Pulses through a canopy: first return on it, maybe one inside, last on the ground.
    under = np.isfinite(canopy) & ~occupied
    gap = rng.random(n) < 0.12  # some pulses find a gap and only reach the ground
    first_on_canopy = under & ~gap
    n_first = int(first_on_canopy.sum())
    mid = rng.random(n_first) < 0.45
    reach_ground = rng.random(n_first) < 0.8
    fi = np.flatnonzero(first_on_canopy)
    top = canopy[fi] - rng.uniform(0.0, 0.6, n_first)
    n_ret = 1 + mid.astype(np.uint8) + reach_ground.astype(np.uint8)

    # Single-return pulses (ground, roads, roofs, canopy gaps).
    single = ~first_on_canopy
    xs_parts = [px[single], px[fi]]
    ys_parts = [py[single], py[fi]]
    zs_parts = [surface[single], top]
    cls_parts = [cls[single], np.full(n_first, 5, np.uint8)]
    rn_parts = [np.ones(int(single.sum()), np.uint8), np.ones(n_first, np.uint8)]
    nr_parts = [np.ones(int(single.sum()), np.uint8), n_ret]
    mi = fi[mid]
    mid_z = ground[mi] + 1.0 + rng.random(mi.size) * (canopy[mi] - ground[mi] - 1.5)
    xs_parts.append(px[mi] + rng.normal(0, 0.05, mi.size))
    ys_parts.append(py[mi] + rng.normal(0, 0.05, mi.size))
    zs_parts.append(mid_z)
    cls_parts.append(np.full(mi.size, 5, np.uint8))
    rn_parts.append(np.full(mi.size, 2, np.uint8))
    nr_parts.append(n_ret[mid])
    gi = fi[reach_ground]
    xs_parts.append(px[gi] + rng.normal(0, 0.08, gi.size))
    ys_parts.append(py[gi] + rng.normal(0, 0.08, gi.size))
    zs_parts.append(ground[gi] + rng.normal(0, 0.03, gi.size))
    cls_parts.append(np.full(gi.size, 2, np.uint8))
    rn_parts.append(n_ret[reach_ground])
    nr_parts.append(n_ret[reach_ground])

    # Noise: birds / haze high above, multipath far below, plus LAS 1.4 high noise.
    n_low, n_high, n_withheld = 120, 60, 40
    for count, code, lo, hi in (
        (n_low, 7, 40.0, 300.0),
        (n_low, 7, -40.0, -5.0),
        (n_high, 18, 100.0, 500.0),
        (n_withheld, 1, 20.0, 120.0),
    ):
        k = rng.integers(0, n, count)
        xs_parts.append(px[k])
        ys_parts.append(py[k])
        zs_parts.append(surface[k] + rng.uniform(lo, hi, count))
        cls_parts.append(np.full(count, code, np.uint8))
        rn_parts.append(np.ones(count, np.uint8))
        nr_parts.append(np.ones(count, np.uint8))
    withheld = np.zeros(sum(a.size for a in xs_parts), dtype=bool)
    withheld[-n_withheld:] = True

    x = np.concatenate(xs_parts)
    y = np.concatenate(ys_parts)
    z = np.concatenate(zs_parts)
    classification = np.concatenate(cls_parts)
    intensity_by_class = np.zeros(256, np.float64)
    intensity_by_class[[2, 5, 6, 7, 11, 18]] = [900, 600, 1400, 200, 700, 150]
    intensity = np.clip(
        intensity_by_class[classification] * rng.uniform(0.7, 1.3, x.size), 0, 65535
    ).astype(np.uint16)
    return CampusPoints(
        x=x,
        y=y,
        z=z,
        classification=classification,
        return_number=np.concatenate(rn_parts),
        number_of_returns=np.concatenate(nr_parts),
        withheld=withheld,
        intensity=intensity,
        n_buildings=len(buildings),
        n_trees=len(trees),
    )


def synthesize_campus(path, *, seed: int = SYNTHETIC_SEED) -> Path:
    """Write the synthetic campus as LAS 1.4 point format 6 (EPSG:6341+5703), atomically.

    Parameters
    ----------
    path : str or Path
        Output ``.las`` (``.laz`` compresses with lazrs).
    seed : int
        Seed of the generator; the same seed gives the same file, byte for byte.

    Returns
    -------
    Path
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise TerrainError(f"{path}: directory {directory} does not exist")
    points = generate_campus_points(seed)
    frame = LocalFrame(CAMPUS.origin)
    crs = CRS.from_user_input(CAMPUS_CRS)
    horizontal = crs.sub_crs_list[0]
    to_file = Transformer.from_crs(frame.crs, horizontal, always_xy=True)
    e0, n0 = frame.origin_utm
    east, north = to_file.transform(points.x + e0, points.y + n0)

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.01, 0.01, 0.01])
    header.offsets = np.array(
        [np.floor(np.min(east) / 1000) * 1000, np.floor(np.min(north) / 1000) * 1000, 0.0]
    )
    header.system_identifier = "qpsfly synthetic"
    header.generating_software = f"qpsfly ua_campus v{GENERATOR_VERSION} seed {seed}"
    header.creation_date = datetime.date(2023, 1, 1)
    header.add_crs(crs)
    las = laspy.LasData(header)
    las.x = east
    las.y = north
    las.z = points.z
    las.classification = points.classification
    las.return_number = points.return_number
    las.number_of_returns = points.number_of_returns
    las.withheld = points.withheld.astype(np.uint8)
    las.intensity = points.intensity
    las.gps_time = 3.0e8 + np.arange(points.x.size) * 1e-5
    las.point_source_id = np.full(points.x.size, 1, np.uint16)

    with atomic_output(path, TerrainError, "LAS") as tmp:
        las.write(tmp)
    return path


SITES = {"ua_campus": synthesize_campus}


def synthesize(name: str, path, *, seed: int = SYNTHETIC_SEED) -> Path:
    """Write the synthetic site ``name`` (see :data:`SITES`) to ``path``."""
    try:
        generator = SITES[name]
    except KeyError:
        raise TerrainError(f"unknown synthetic site {name!r} (known: {', '.join(SITES)})") from None
    return generator(path, seed=seed)
