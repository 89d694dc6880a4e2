"""Velodyne HDL-32E model: a spinning sensor whose 1085 firings per revolution each have their
own time and pose (no motion compensation, like the real .bin files), 32 lasers at the real
elevations, first-surface returns from the world's prisms or the ground, ~2 cm range noise,
range-dependent dropouts and material-dependent intensity (integers 0..101).

Speed: the per-(pair, laser) search and the per-(firing, laser) returns are numba kernels
(``_object_hits_kernel``, ``_returns_kernel``) doing the numpy reference's operations
(``_object_hits_reference``, ``_returns_reference``; ``RSS_NUMBA=0``) in its order, in float32
where it uses float32, with the same random draws: the same scans bit for bit (tests compare
them). The sensor-frame ray directions and the ego-body mask are cached per sensor."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.classes import TRAIN_ID
from pipeline.sim.calib import HDL32E_ELEVATIONS, VELODYNE_Z_OFFSET
from pipeline.sim.lidar_dirs import laser_dirs
from pipeline.numba_kernels import KERNELS, jit
from pipeline.sim.raycast import candidates, cast, clip_one, clip_reference
from pipeline.sim.route import BLOCK_PITCH_M, Route
from pipeline.sim.world import FRONT, ROAD_HALF_M, World, ground_class

FIRINGS = 1085
PERIOD_US = 49_800
MAX_RANGE_M = 100.0
RANGE_NOISE_M = 0.02
# The ego car's own body (vehicle frame boxes: x, y, z ranges) hides the lasers that point at
# it: those firings give no return, as the real files (which drop returns under 1 m) suggest.
EGO_BODY = (((-2.8, 0.2), (-0.85, 0.85), (0.05, 1.3)),     # cabin and roof
            ((0.3, 2.0), (-0.9, 0.9), (0.45, 1.3)))      # bonnet
# mean intensity (0..101) per trainId
_INTENSITY = np.full(256, 20.0)
for _name, _v in {"road": 10, "sidewalk": 22, "building": 34, "wall": 40, "fence": 30, "pole": 45,
                  "traffic light": 60, "traffic sign": 96, "vegetation": 26, "terrain": 16,
                  "person": 18, "rider": 22, "car": 52, "truck": 48, "bus": 50, "bicycle": 32}.items():
    _INTENSITY[TRAIN_ID[_name]] = _v


@dataclass
class LidarScan:
    """One revolution: per-firing arrays in raw layout plus the per-slot trainId (255 = no return)."""

    timestamps: np.ndarray   # (N,) int64, per firing
    azimuth: np.ndarray      # (N,) uint16, 1/100 degree
    ranges: np.ndarray       # (32, N) uint16, 2 mm units, 0 = no return
    intensity: np.ndarray    # (32, N) uint8
    label: np.ndarray        # (32, N) uint8 trainId, 255 where no return

    @property
    def name_ts(self) -> int:
        """The scan's file name: the time of the middle firing (N // 2)."""
        return int(self.timestamps[len(self.timestamps) // 2])


def points_from_raw(ranges: np.ndarray, azimuth: np.ndarray, intensity: np.ndarray, label: np.ndarray,
                    kernel: bool | None = None):
    """Points (M,3) float32 in the sensor frame, intensity (M,) float32, label (M,) for returns
    > 1 m in laser-major order (all firings of laser 0, then laser 1...): the real .bin order and
    the SDK's raw-PNG maths, so the .bin equals velodyne_raw_to_points of the raw scan. The
    kernel (kernel None = RSS_NUMBA) takes numpy's sines and cosines per laser and firing and
    does the reference's products per return (~1.1 -> ~0.2 ms a scan, the same bits)."""
    if not (KERNELS if kernel is None else kernel):
        return _points_reference(ranges, azimuth, intensity, label)
    az = np.radians(azimuth.astype(np.float64) / 100.0)
    el = HDL32E_ELEVATIONS
    return _points_kernel(np.ascontiguousarray(ranges), np.ascontiguousarray(intensity), np.ascontiguousarray(label),
                          np.cos(el), np.sin(el), np.sin(az), -np.cos(az), VELODYNE_Z_OFFSET)


def _points_reference(ranges: np.ndarray, azimuth: np.ndarray, intensity: np.ndarray, label: np.ndarray):
    lz, col = np.nonzero(ranges > 500)          # raw range > 1 m (500 * 0.002 rounds to 1.0), laser-major
    r = ranges[lz, col].astype(np.float64) * 0.002
    az = np.radians(azimuth.astype(np.float64) / 100.0)
    el = HDL32E_ELEVATIONS
    xy = np.cos(el)[lz] * r
    pts = np.empty((len(r), 3), np.float32)
    pts[:, 0] = np.sin(az)[col] * xy
    pts[:, 1] = -np.cos(az)[col] * xy
    pts[:, 2] = np.sin(el)[lz] * r - VELODYNE_Z_OFFSET
    return pts, intensity[lz, col].astype(np.float32), label[lz, col]


@jit
def _points_kernel(ranges, intensity, label, cos_el, sin_el, sin_az, neg_cos_az, z_off):
    """_points_reference return by return (laser-major), from its sine and cosine tables."""
    L, N = ranges.shape
    m = 0
    for j in range(L):
        for i in range(N):
            m += ranges[j, i] > 500
    pts = np.empty((m, 3), np.float32)
    inten = np.empty(m, np.float32)
    lab = np.empty(m, label.dtype)
    q = 0
    for j in range(L):
        for i in range(N):
            if ranges[j, i] > 500:
                r = np.float64(ranges[j, i]) * 0.002
                xy = cos_el[j] * r
                pts[q, 0] = np.float32(sin_az[i] * xy)
                pts[q, 1] = np.float32(neg_cos_az[i] * xy)
                pts[q, 2] = np.float32(sin_el[j] * r - z_off)
                inten[q] = np.float32(intensity[j, i])
                lab[q] = label[j, i]
                q += 1
    return pts, inten, lab


_EGO_CACHE: dict = {}


def _ego_body_mask(T_vs: np.ndarray, dirs_s: np.ndarray) -> np.ndarray:
    """(N, L) True where the laser ray meets the ego car's body (slab test in the vehicle frame)."""
    o = T_vs[:3, :3] @ np.array([0.0, 0.0, -VELODYNE_Z_OFFSET]) + T_vs[:3, 3]
    d = dirs_s @ T_vs[:3, :3].T
    hit = np.zeros(dirs_s.shape[:2], dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for box in EGO_BODY:
            t_lo = np.full(hit.shape, -np.inf)
            t_hi = np.full(hit.shape, np.inf)
            for a, (lo, hi) in enumerate(box):
                t1, t2 = (lo - o[a]) / d[..., a], (hi - o[a]) / d[..., a]
                inside = (o[a] >= lo) & (o[a] <= hi)
                t1 = np.where(d[..., a] == 0, np.where(inside, -np.inf, np.inf), t1)
                t2 = np.where(d[..., a] == 0, np.where(inside, np.inf, -np.inf), t2)
                t_lo = np.maximum(t_lo, np.minimum(t1, t2))
                t_hi = np.minimum(t_hi, np.maximum(t1, t2))
            hit |= (t_lo <= t_hi) & (t_hi > 0)
    return hit


def _object_hits_reference(world: World, iv, o, slope32, slope, dirs_w, hor, t, N: int, L: int):
    """Per (firing, laser): horizontal distance to the first object face (inf: none) and the
    object (-1: none). The candidate search runs in float32 on the column ray's intervals; each
    winner is re-clipped exactly with its own laser's horizontal direction."""
    best = np.full((N, L), np.inf)
    best_obj = np.full((N, L), -1, dtype=np.int64)
    if len(iv.ray):
        f4 = np.float32                                          # candidate search in float32;
        oz = o[iv.ray, 2].astype(f4)[:, None]                    # winners are re-clipped exactly
        m = slope32[iv.ray]                                      # (Q, L)
        zt, zb = world.z_top[iv.obj].astype(f4)[:, None], world.z_bot[iv.obj].astype(f4)[:, None]
        s_in, s_out = iv.s_in.astype(f4)[:, None], iv.s_out.astype(f4)[:, None]
        z_in = m * s_in
        z_in += oz
        h = np.where((z_in >= zt) & (z_in <= zb), s_in, f4(np.inf))                # side face
        with np.errstate(divide="ignore", invalid="ignore"):
            s_top = (zt - oz) / m
            s_bot = (zb - oz) / m
        top = (z_in < zt) & (s_top >= s_in) & (s_top <= s_out) & (m > 0)
        bot = (z_in > zb) & (s_bot >= s_in) & (s_bot <= s_out) & (m < 0)
        np.copyto(h, s_top, where=top)
        np.copyto(h, s_bot, where=bot)
        order = np.argsort(iv.ray, kind="stable")
        rs = iv.ray[order]
        starts = np.r_[0, np.nonzero(np.diff(rs))[0] + 1]
        best[rs[starts]] = np.minimum.reduceat(h[order], starts, axis=0)
        qq, ll = np.nonzero(np.isfinite(h) & (h == best[iv.ray]))
        best_obj[iv.ray[qq], ll] = iv.obj[qq]
        # exact hit of each winning laser with its own horizontal direction (the column ray
        # above is the el = 0 laser's; the sensor's tilt turns the others by up to ~1 degree)
        ii, ll = np.nonzero(best_obj >= 0)
        if len(ii):
            k = best_obj[ii, ll]
            dl = dirs_w[ii, ll, :2] / hor[ii, ll, None]
            s_in, s_out, ok = clip_reference(world, k, o[ii, :2], dl, t[ii])
            s_in = np.maximum(s_in, 0.0)
            m, oz = slope[ii, ll], o[ii, 2]
            zt, zb = world.z_top[k], world.z_bot[k]
            z_in = oz + m * s_in
            with np.errstate(divide="ignore", invalid="ignore"):
                s_top, s_bot = (zt - oz) / m, (zb - oz) / m
            h_ex = np.where((z_in >= zt) & (z_in <= zb), s_in,
                            np.where((z_in < zt) & (m > 0) & (s_top <= s_out), s_top,
                                     np.where((z_in > zb) & (m < 0) & (s_bot <= s_out), s_bot, np.nan)))
            good = ok & np.isfinite(h_ex) & (h_ex >= s_in)
            best[ii[good], ll[good]] = h_ex[good]
            # grazing an edge that only the column ray met: no object hit (ground or sky)
            best[ii[~good], ll[~good]] = np.inf
            best_obj[ii[~good], ll[~good]] = -1
    return best, best_obj


def simulate_scan(world: World, route: Route, T_vs: np.ndarray, t_start_us: int, az0: float,
                  rng: np.random.Generator) -> LidarScan:
    """One revolution starting at t_start_us with the first firing at azimuth az0 (rad)."""
    N, L = FIRINGS, len(HDL32E_ELEVATIONS)
    t = t_start_us + np.round(np.arange(N) * (PERIOD_US / N)).astype(np.int64)
    az_q = np.round(np.degrees((az0 + np.arange(N) * 2 * np.pi / N) % (2 * np.pi)) * 100).astype(np.int64) % 36000
    T_ws = route.poses(t) @ T_vs                                  # (N,4,4) sensor pose per firing
    R = T_ws[:, :3, :3]
    o = T_ws[:, :3, 3] + R[:, :, 2] * (-VELODYNE_Z_OFFSET)       # laser origin
    key = (T_vs.tobytes(), az_q.tobytes())          # every scan of a drive has the same firing azimuths
    if key not in _EGO_CACHE:
        az = np.radians(az_q / 100.0)
        el = HDL32E_ELEVATIONS
        dirs_s = np.stack([np.cos(el)[None, :] * np.sin(az)[:, None], -np.cos(el)[None, :] * np.cos(az)[:, None],
                           np.broadcast_to(np.sin(el)[None, :], (N, L))], axis=-1)
        col_s = np.stack([np.sin(az), -np.cos(az), np.zeros(N)], axis=1)
        if len(_EGO_CACHE) >= 4:
            _EGO_CACHE.clear()
        _EGO_CACHE[key] = (dirs_s, col_s, _ego_body_mask(T_vs, dirs_s))
    dirs_s, col_s, ego = _EGO_CACHE[key]
    dirs_w, hor, slope, slope32 = laser_dirs(dirs_s, R)            # (N, L, 3), (N, L) x 3
    col = np.einsum("nij,nj->ni", R, col_s)[:, :2]
    col /= np.linalg.norm(col, axis=1, keepdims=True)
    mid = N // 2
    cand = candidates(world, o[mid], int(t[mid]), MAX_RANGE_M + 2.0)
    iv = cast(world, cand, o[:, :2], col, t, groups=2)

    if KERNELS:
        best, best_obj = _object_hits_kernel(iv.ray, iv.obj, iv.s_in, iv.s_out, o, slope32, slope, dirs_w, hor, t,
                                             world.z_top, world.z_bot, world.normals, world.edge_c, world.vel,
                                             world.t0_us)
        # the same draws in the same order as the reference
        noise_r = rng.normal(0.0, RANGE_NOISE_M, size=(N, L))
        gain = rng.uniform(0.8, 1.2, size=(N, L))
        noise_i = rng.normal(0, 3, size=(N, L))
        u_drop = rng.random((N, L))
        ranges, inten, label = _returns_kernel(best, best_obj, slope, hor, dirs_w, o, col, ego, world.train_id,
                                               _INTENSITY, noise_r, gain, noise_i, u_drop, BLOCK_PITCH_M,
                                               FRONT, ROAD_HALF_M, TRAIN_ID["road"], TRAIN_ID["sidewalk"],
                                               TRAIN_ID["terrain"], MAX_RANGE_M)
    else:
        best, best_obj = _object_hits_reference(world, iv, o, slope32, slope, dirs_w, hor, t, N, L)
        ranges, inten, label = _returns_reference(world, best, best_obj, slope, hor, dirs_w, o, col, ego, rng)
    return LidarScan(timestamps=t, azimuth=az_q.astype(np.uint16), ranges=ranges, intensity=inten, label=label)


def _returns_reference(world: World, best, best_obj, slope, hor, dirs_w, o, col, ego, rng):
    """(32, N) ranges, intensity and labels from the object hits: the ground where it comes first,
    then noise, intensity and dropouts."""
    N, L = best.shape
    with np.errstate(divide="ignore"):
        h_ground = np.where(slope > 0, -o[:, 2:3] / slope, np.inf)
    ground = h_ground < best
    h_hit = np.where(ground, h_ground, best)
    rng_m = h_hit / hor
    hit_xy = o[:, None, :2] + col[:, None, :] * h_hit[..., None]
    label = np.full((N, L), 255, dtype=np.uint8)
    obj_hit = ~ground & (best_obj >= 0)
    label[obj_hit] = world.train_id[best_obj[obj_hit]]
    gmask = ground & np.isfinite(h_hit)
    label[gmask] = ground_class(hit_xy[gmask][:, 0], hit_xy[gmask][:, 1])

    # noise, dropouts, intensity
    rng_m = rng_m + rng.normal(0.0, RANGE_NOISE_M, size=rng_m.shape)
    inc = np.abs(np.where(ground, np.abs(dirs_w[..., 2]), hor))  # crude cosine of incidence
    inten = 0.6 * _INTENSITY[label] * (0.45 + 0.55 * inc) * rng.uniform(0.8, 1.2, size=label.shape)
    inten = np.clip(np.round(inten + rng.normal(0, 3, size=label.shape)), 0, 101)
    p_drop = 0.015 + 0.6 * np.clip(rng_m / MAX_RANGE_M, 0, 1) ** 2 + 0.3 * (inten < 2)
    p_drop = p_drop + 0.05 * (label == TRAIN_ID["road"])      # dark (wet) asphalt
    keep = ~ego & np.isfinite(rng_m) & (rng_m < MAX_RANGE_M) & (label != 255) & (rng.random(label.shape) > p_drop)
    ranges = np.where(keep, np.clip(np.round(rng_m / 0.002), 0, 65535), 0).astype(np.uint16)
    label = np.where(keep & (ranges > 500), label, 255).astype(np.uint8)
    inten = np.where(keep, inten, 0).astype(np.uint8)
    return ranges.T.copy(), inten.T.copy(), label.T.copy()


@jit
def _object_hits_kernel(ray, obj, s_in64, s_out64, o, slope32, slope, dirs_w, hor, t, z_top, z_bot,
                        normals, edge_c, vel, t0_us):
    """``_object_hits_reference`` pair by pair: the same float32 search (the same operations on
    the same float32 values; ties go to the last pair, as numpy's fancy assignment does), then the
    same float64 re-clip of each winner."""
    N, L = slope.shape
    inf32 = np.float32(np.inf)
    best32 = np.full((N, L), inf32, np.float32)
    best_obj = np.full((N, L), -1, np.int64)
    for q in range(ray.shape[0]):
        r, k = ray[q], obj[q]
        oz, zt, zb = np.float32(o[r, 2]), np.float32(z_top[k]), np.float32(z_bot[k])
        si, so = np.float32(s_in64[q]), np.float32(s_out64[q])
        for j in range(L):
            m = slope32[r, j]
            z_in = m * si
            z_in = z_in + oz
            h = si if (z_in >= zt and z_in <= zb) else inf32
            if z_in < zt and m > 0:
                s_top = (zt - oz) / m
                if s_top >= si and s_top <= so:
                    h = s_top
            elif z_in > zb and m < 0:
                s_bot = (zb - oz) / m
                if s_bot >= si and s_bot <= so:
                    h = s_bot
            b = best32[r, j]
            if h < b:
                best32[r, j] = h
                best_obj[r, j] = k
            elif h == b and h < inf32:
                best_obj[r, j] = k
    best = np.full((N, L), np.inf)
    for i in range(N):
        for j in range(L):
            k = best_obj[i, j]
            if k < 0:
                continue
            s_in, s_out, ok = clip_one(normals, edge_c, vel, t0_us, k, o[i, 0], o[i, 1],
                                       dirs_w[i, j, 0] / hor[i, j], dirs_w[i, j, 1] / hor[i, j], t[i])
            s_in = s_in if s_in > 0.0 else 0.0
            m, oz, zt, zb = slope[i, j], o[i, 2], z_top[k], z_bot[k]
            z_in = oz + m * s_in
            s_top, s_bot = (zt - oz) / m, (zb - oz) / m
            if z_in >= zt and z_in <= zb:
                h = s_in
            elif z_in < zt and m > 0 and s_top <= s_out:
                h = s_top
            elif z_in > zb and m < 0 and s_bot <= s_out:
                h = s_bot
            else:
                h = np.nan
            if ok and np.isfinite(h) and h >= s_in:
                best[i, j] = h
            else:                       # grazing an edge that only the column ray met
                best_obj[i, j] = -1
    return best, best_obj


@jit
def _returns_kernel(best, best_obj, slope, hor, dirs_w, o, col, ego, train_id, lut, noise_r, gain, noise_i,
                    u_drop, pitch, front, road_half, road, sidewalk, terrain, max_range):
    """``_returns_reference`` per (firing, laser), the same operations in the same order, written
    straight into the (32, N) layout."""
    N, L = best.shape
    ranges = np.zeros((L, N), np.uint16)
    inten = np.zeros((L, N), np.uint8)
    label = np.full((L, N), 255, np.uint8)
    for i in range(N):
        oz = o[i, 2]
        for j in range(L):
            m = slope[i, j]
            h_ground = -oz / m if m > 0 else np.inf
            b = best[i, j]
            ground = h_ground < b
            h_hit = h_ground if ground else b
            lab = 255
            if ground:
                if np.isfinite(h_hit):
                    x = o[i, 0] + col[i, 0] * h_hit
                    y = o[i, 1] + col[i, 1] * h_hit
                    d = min(abs(x - pitch * np.rint(x / pitch)), abs(y - pitch * np.rint(y / pitch)))
                    lab = road if d < road_half else (sidewalk if d < front else terrain)
            elif best_obj[i, j] >= 0:
                lab = train_id[best_obj[i, j]]
            r = h_hit / hor[i, j] + noise_r[i, j]
            inc = abs(abs(dirs_w[i, j, 2]) if ground else hor[i, j])
            v = 0.6 * lut[lab] * (0.45 + 0.55 * inc) * gain[i, j]
            v = min(max(np.rint(v + noise_i[i, j]), 0.0), 101.0)
            c = min(max(r / max_range, 0.0), 1.0)
            p_drop = 0.015 + 0.6 * (c * c) + (0.3 if v < 2 else 0.0)
            p_drop = p_drop + (0.05 if lab == road else 0.0)
            if (not ego[i, j]) and np.isfinite(r) and r < max_range and lab != 255 and u_drop[i, j] > p_drop:
                q = min(max(np.rint(r / 0.002), 0.0), 65535.0)
                ranges[j, i] = np.uint16(q)
                inten[j, i] = np.uint8(v)
                if q > 500:
                    label[j, i] = lab
    return ranges, inten, label
