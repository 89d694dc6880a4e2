"""Pose files of a simulated drive, all from the true trajectory: gps/ins.csv (the INS sensor's
pose, NED, with UTM northing/easting and lat/lon), vo/vo.csv (consecutive stereo frames, vehicle
frame, small documented noise), gt/radar_odometry.csv (consecutive radar scans, radar frame,
exact) and sim/trajectory.csv (T_world_vehicle at 100 Hz, the world.json frame).

Every seed is its own place: the world frame is local, and gps/ins.csv adds ``utm_origin(seed)``
(seed 0: UTM_ORIGIN, Oxford; others on a grid of towns km apart), so drives of different seeds
never share the map squares that the dataset's split is assigned by."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.geometry import se3_from_xyzrpy, se3_inverse, se3_to_xyzrpy
from pipeline.seeding import rng_for
from pipeline.sim.route import Route

UTM_ZONE = "30U"                       # Oxford
UTM_ORIGIN = (5735000.0, 620000.0)     # (northing, easting) of seed 0's world frame origin
TOWN_SPACING_M = (10_000.0, 6_000.0)   # (northing, easting) between neighbouring towns' origins
# towns per row: easting UTM_ORIGIN + 6 km * c for c in -64..35 (236 km .. 830 km), nearest to
# Oxford first (0, 1, -1, 2, -2, ...)
TOWN_COLUMNS = tuple(sorted(range(-64, 36), key=lambda c: (abs(c), -c)))
ZONE_NORTHING_M = (5_320_000.0, 6_200_000.0)   # inside band U (48..56 N)
ALTITUDE_ORIGIN_M = 60.0
VO_NOISE = (0.002, 0.002, 0.001, 1e-4, 1e-4, 2e-4)   # per-row sigma: x y z (m) roll pitch yaw (rad)


def utm_to_latlon(northing: np.ndarray, easting: np.ndarray, zone: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 inverse transverse Mercator (Snyder 1987), northern hemisphere; degrees."""
    a, f, k0 = 6378137.0, 1 / 298.257223563, 0.9996
    e2 = f * (2 - f)
    ep2 = e2 / (1 - e2)
    x = np.asarray(easting, dtype=np.float64) - 500000.0
    M = np.asarray(northing, dtype=np.float64) / k0
    mu = M / (a * (1 - e2 / 4 - 3 * e2 ** 2 / 64 - 5 * e2 ** 3 / 256))
    e1 = (1 - np.sqrt(1 - e2)) / (1 + np.sqrt(1 - e2))
    phi1 = (mu + (3 * e1 / 2 - 27 * e1 ** 3 / 32) * np.sin(2 * mu)
            + (21 * e1 ** 2 / 16 - 55 * e1 ** 4 / 32) * np.sin(4 * mu)
            + (151 * e1 ** 3 / 96) * np.sin(6 * mu) + (1097 * e1 ** 4 / 512) * np.sin(8 * mu))
    s, c, t = np.sin(phi1), np.cos(phi1), np.tan(phi1)
    C1, T1 = ep2 * c ** 2, t ** 2
    N1 = a / np.sqrt(1 - e2 * s ** 2)
    R1 = a * (1 - e2) / (1 - e2 * s ** 2) ** 1.5
    D = x / (N1 * k0)
    lat = phi1 - (N1 * t / R1) * (D ** 2 / 2 - (5 + 3 * T1 + 10 * C1 - 4 * C1 ** 2 - 9 * ep2) * D ** 4 / 24
                                  + (61 + 90 * T1 + 298 * C1 + 45 * T1 ** 2 - 252 * ep2 - 3 * C1 ** 2) * D ** 6 / 720)
    lon = (D - (1 + 2 * T1 + C1) * D ** 3 / 6
           + (5 - 2 * C1 + 28 * T1 - 3 * C1 ** 2 + 8 * ep2 + 24 * T1 ** 2) * D ** 5 / 120) / c
    return np.degrees(lat), (zone - 1) * 6 - 180 + 3 + np.degrees(lon)


def utm_origin(seed: int) -> tuple[float, float]:
    """(northing, easting) of seed's world origin, on whole kilometres (the street grid stays on
    round UTM numbers). Seed 0: UTM_ORIGIN. Seed k != 0: m = |k| - 1 gives the column
    TOWN_COLUMNS[m % 100] (easting UTM_ORIGIN + 6 km * column: seeds 1, 2, 3, ... at 0, +6,
    -6, +12, ... km) and the row m // 100 (northing UTM_ORIGIN +- 10 km * (row + 1): north for
    k > 0, south for k < 0). A seeded route stays within 2.6 km of its origin
    (route.GRID_REACH_BLOCKS), so towns 6 km / 10 km apart never share a map square. Seeds
    4601 and above (-4101 and below) would leave band U: ValueError."""
    seed = int(seed)
    if seed == 0:
        return UTM_ORIGIN
    row, col = divmod(abs(seed) - 1, len(TOWN_COLUMNS))
    northing = UTM_ORIGIN[0] + np.sign(seed) * TOWN_SPACING_M[0] * (row + 1)
    if not ZONE_NORTHING_M[0] <= northing <= ZONE_NORTHING_M[1]:
        raise ValueError(f"seed {seed}: its town would lie outside UTM zone {UTM_ZONE}")
    return float(northing), UTM_ORIGIN[1] + TOWN_SPACING_M[1] * TOWN_COLUMNS[col]


def ins_columns(route: Route, ts: np.ndarray, T_vehicle_ins: np.ndarray, seed: int = 0) -> dict[str, np.ndarray]:
    """gps/ins.csv columns: pose of the INS = T_world_vehicle @ T_vehicle_ins (NED), velocities
    by central differences of the INS position; northing/easting = utm_origin(seed) + world x, y."""
    T = route.poses(ts) @ T_vehicle_ins
    v = se3_to_xyzrpy(T)
    pa = (route.poses(ts - 1000) @ T_vehicle_ins)[:, :3, 3]
    pb = (route.poses(ts + 1000) @ T_vehicle_ins)[:, :3, 3]
    vel = (pb - pa) / 2e-3
    origin = utm_origin(seed)
    northing, easting = origin[0] + v[:, 0], origin[1] + v[:, 1]
    lat, lon = utm_to_latlon(northing, easting, int(UTM_ZONE[:-1]))
    n = len(ts)
    return {"timestamp": ts.astype(np.int64), "ins_status": np.array(["INS_SOLUTION_GOOD"] * n),
            "latitude": lat, "longitude": lon, "altitude": ALTITUDE_ORIGIN_M - v[:, 2],
            "northing": northing, "easting": easting, "down": v[:, 2],
            "utm_zone": np.array([UTM_ZONE] * n), "velocity_north": vel[:, 0],
            "velocity_east": vel[:, 1], "velocity_down": vel[:, 2],
            "roll": v[:, 3], "pitch": v[:, 4], "yaw": v[:, 5]}


def relative_rows(T_world_frame: np.ndarray) -> np.ndarray:
    """(M-1, 6) xyzrpy of T_dst_src = inv(T_world(t_k)) @ T_world(t_k+1) (src = the later frame)."""
    return se3_to_xyzrpy(se3_inverse(T_world_frame[:-1]) @ T_world_frame[1:])


def vo_columns(route: Route, ts: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    """vo/vo.csv: consecutive stereo frames in the vehicle frame, each row perturbed by a small
    independent error (VO_NOISE sigmas) so that chained VO drifts like real VO."""
    T = route.poses(ts)
    rel = se3_from_xyzrpy(relative_rows(T))
    noise = rng_for(seed, "sim", "vo").normal(0.0, 1.0, size=(len(rel), 6)) * np.array(VO_NOISE)
    v = se3_to_xyzrpy(rel @ se3_from_xyzrpy(noise))
    return _rel_dict(ts, v)


def radar_odometry_columns(route: Route, ts: np.ndarray, T_vehicle_radar: np.ndarray) -> dict[str, np.ndarray]:
    """gt/radar_odometry.csv: relative radar poses between consecutive scans' row-0 times,
    planar like the real file: x, y, yaw exact (the motion of the level frame at the radar: the
    radar extrinsic without its roll and pitch), z = roll = pitch = 0."""
    from pipeline.robotcar.poses import level_frame

    v = relative_rows(route.poses(ts) @ level_frame(T_vehicle_radar))
    v[:, 2:5] = 0.0
    cols = _rel_dict(ts, v)
    cols["source_radar_timestamp"] = cols["source_timestamp"].copy()
    cols["destination_radar_timestamp"] = cols["destination_timestamp"].copy()
    return cols


def _rel_dict(ts: np.ndarray, v: np.ndarray) -> dict[str, np.ndarray]:
    cols = {"source_timestamp": ts[1:].astype(np.int64), "destination_timestamp": ts[:-1].astype(np.int64)}
    for i, c in enumerate(("x", "y", "z", "roll", "pitch", "yaw")):
        cols[c] = v[:, i]
    return cols


def write_trajectory(path: Path, route: Route, ts: np.ndarray) -> None:
    """sim/trajectory.csv: timestamp,x,y,z,roll,pitch,yaw of T_world_vehicle (world.json frame)."""
    v = se3_to_xyzrpy(route.poses(ts))
    lines = ["timestamp,x,y,z,roll,pitch,yaw"]
    lines += [f"{int(t)}," + ",".join(repr(float(x)) for x in row) for t, row in zip(ts, v)]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
