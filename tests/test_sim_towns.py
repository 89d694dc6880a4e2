"""Every seed its own town (issue 12): seeded routes on the street grid (left and right turns,
never back onto a street already driven, seeded top speeds, start speed and stops), seeded
traffic densities, and a UTM origin per seed so that drives never share a split square; seed 0
stays byte-identical to the original staircase drive."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.sim import calib, poses
from pipeline.sim.drive import (INS_PERIOD_US, SENSOR_DELAY_US, T0_US, TRAJECTORY_PERIOD_US,
                                build_scene)
from pipeline.sim.route import (ACC, BLOCK_PITCH_M, DEC, GRID_REACH_BLOCKS, LANE_OFFSET_M,
                                LAT_ACC, V_MAX, build_route, town_plan, turn_letters)
from pipeline.sim.world import TownParams, town_params
from pipeline.stages.splits import square_of

REPO = Path(__file__).resolve().parents[1]
SEEDS = range(1, 17)
DEFAULT_S = 43.0                       # the default drive's route: 40 s + 3 s margin (build_scene)


def _digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _scene_digests(seconds: float) -> tuple[str, str, str, int]:
    route, w = build_scene(0, seconds)
    ts = np.arange(T0_US, T0_US + int((seconds + 0.75) * 1e6), 20_000, dtype=np.int64)
    ins = poses.ins_columns(route, ts, calib.T_vehicle_sensor("ins"))
    cols = [ins[k].astype(str) if ins[k].dtype.kind == "U" else ins[k] for k in sorted(ins)]
    return (_digest(route.s_path, route.xy_path, route.yaw_path, route.t_table, route.s_table),
            _digest(w.verts, w.nv, w.z_top, w.z_bot, w.train_id, w.vel), _digest(*cols), len(w.nv))


# ------------------------------------------------------------------ seed 0 is unchanged
# Digests computed with the code before seeded towns (a git worktree of commit 1bf57bd, the
# same _scene_digests): route tables, every world primitive, the INS columns; (tiny, default).
SEED0_BEFORE = {1.2: ("897281f4efda002e", "6716140c47d78282", "95f1c2fa8cf6c66e", 3031),
                40.0: ("97a2bf0d9efea5c1", "1d6351ad63ea7624", "f921a8a88c844f26", 4781)}


@pytest.mark.parametrize("seconds", sorted(SEED0_BEFORE))
def test_seed0_scene_is_the_one_before_towns(seconds):
    assert _scene_digests(seconds) == SEED0_BEFORE[seconds]


def test_seed0_matches_the_default_drive_on_disk(tmp_path):
    """The shipped default drive's pose files and world regenerate byte for byte."""
    from pipeline.robotcar import write_ins
    seq = REPO / "data" / "raw" / "sim-default"
    if not (seq / "sim" / "info.json").is_file():
        pytest.skip("data/raw/sim-default not generated")
    info = json.loads((seq / "sim" / "info.json").read_text())
    if info["seed"] != 0:
        pytest.skip("data/raw/sim-default is not a seed-0 drive")
    seconds = float(info["seconds"])
    assert info["utm_origin"] == list(poses.utm_origin(0)) == list(poses.UTM_ORIGIN)
    route, world = build_scene(0, seconds)
    t_pose = np.arange(T0_US, T0_US + SENSOR_DELAY_US + int(seconds * 1e6) + 500_000, INS_PERIOD_US,
                       dtype=np.int64)
    write_ins(tmp_path / "ins.csv", poses.ins_columns(route, t_pose, calib.T_vehicle_sensor("ins"), 0))
    poses.write_trajectory(tmp_path / "trajectory.csv", route,
                           np.arange(T0_US, t_pose[-1] + 1, TRAJECTORY_PERIOD_US, dtype=np.int64))
    pairs = [("ins.csv", seq / "gps" / "ins.csv"), ("trajectory.csv", seq / "sim" / "trajectory.csv")]
    if (seq / "sim" / "world.json").is_file():
        world.to_json(tmp_path / "world.json")
        pairs.append(("world.json", seq / "sim" / "world.json"))
    for mine, theirs in pairs:
        assert (tmp_path / mine).read_bytes() == theirs.read_bytes(), mine


def test_seed0_keeps_the_staircase_and_the_defaults():
    r = build_route(DEFAULT_S, 0)
    assert r.turns.startswith("RLRLRL") and len(r.stops) == 1 and r.stops[0][1] == 3.0
    assert town_params(0) == TownParams()


# ------------------------------------------------------------------ seeded routes
@pytest.fixture(scope="module")
def routes():
    return {seed: build_route(DEFAULT_S, 0, seed=seed) for seed in [0, *SEEDS]}


def test_routes_differ_per_seed(routes):
    turns = {seed: routes[seed].turns for seed in SEEDS}
    assert turns[1] != turns[2]
    assert len(set(turns.values())) >= 12                      # nearly every seed its own route
    assert sum(("L" in t and "R" in t) for t in turns.values()) >= 12   # not only staircases
    assert not all(t.startswith("RL") for t in turns.values())
    heads = {int(np.round(routes[s].yaw_path[0] / (np.pi / 2))) % 4 for s in SEEDS}
    assert len(heads) >= 3                                     # seeded start directions
    lengths = {round(float(routes[s].s_path[-1])) for s in SEEDS}
    assert len(lengths) >= 12


@pytest.mark.parametrize("seed", SEEDS)
def test_route_stays_on_its_grid_and_never_reverses(routes, seed):
    plan = town_plan(seed, (DEFAULT_S + 10.0) * V_MAX + 2 * BLOCK_PITCH_M)
    c = plan.corners
    d = np.diff(c, axis=0)
    # legs run along grid lines, every corner a grid node, every turn +-90 degrees
    assert np.all((d[:, 0] == 0) ^ (d[:, 1] == 0))
    assert np.all(np.mod(c[1:], BLOCK_PITCH_M) == 0)
    assert turn_letters(c) == plan.turns == routes[seed].turns
    assert np.all((d[:-1] * d[1:]).sum(1) == 0)                 # consecutive legs perpendicular
    # every intersection passed at most once (no street driven twice, no U-turn)
    nodes: list[tuple[int, int]] = []
    for a, b in zip(c[:-1], c[1:]):
        n = int(round(np.abs(b - a).sum()))
        for k in range(n + 1):
            q = a + (b - a) * k / n
            if np.all(np.mod(q, BLOCK_PITCH_M) == 0):
                node = (int(q[0] // BLOCK_PITCH_M), int(q[1] // BLOCK_PITCH_M))
                if not nodes or nodes[-1] != node:
                    nodes.append(node)
    assert len(nodes) == len(set(nodes)) >= 3
    assert max(max(abs(i), abs(j)) for i, j in nodes) <= GRID_REACH_BLOCKS
    # the dense path: on the road, left of the centreline on straights, never near an earlier part
    r = routes[seed]
    xy = r.xy_path
    dist = np.minimum(np.abs(xy[:, 0] - BLOCK_PITCH_M * np.round(xy[:, 0] / BLOCK_PITCH_M)),
                      np.abs(xy[:, 1] - BLOCK_PITCH_M * np.round(xy[:, 1] / BLOCK_PITCH_M)))
    assert dist.max() < 7.0                                     # world.ROAD_HALF_M
    kappa = np.abs(np.gradient(r.yaw_path, r.s_path))
    straight = kappa < 1e-6
    h = r.yaw_path[straight]
    left = np.stack([np.sin(h), -np.cos(h)], 1)                 # NED: left of heading h
    centre = xy[straight] - left * LANE_OFFSET_M                # back onto the centreline
    along_x = np.abs(np.cos(h)) > 0.999
    assert np.all(along_x | (np.abs(np.sin(h)) > 0.999))        # straights run north/south or east/west
    lateral = np.where(along_x, centre[:, 1], centre[:, 0])
    off = np.abs(lateral - BLOCK_PITCH_M * np.round(lateral / BLOCK_PITCH_M))
    assert off.max() < 1e-6                                     # left lane of a grid street
    sub = xy[::40]                                              # every 2 m
    s_sub = r.s_path[::40]
    gap = np.linalg.norm(sub[:, None] - sub[None], axis=2)
    far_along = np.abs(s_sub[:, None] - s_sub[None]) > 60.0
    assert gap[far_along].min() > 20.0
    assert np.all(np.abs(np.diff(r.yaw_path)) < 0.05)          # no reversal: heading continuous


@pytest.mark.parametrize("seed", [1, 2, 7, 13, 14])
def test_route_keeps_speed_curvature_and_acceleration_limits(routes, seed):
    r = routes[seed]
    t = np.arange(0.05, DEFAULT_S, 0.05)                       # speed() looks 1 ms either side
    ts = (t * 1e6).astype(np.int64)
    v = r.speed(ts)
    assert v.max() <= V_MAX + 1e-3 and v.min() >= 0
    s = np.interp(t, r.t_table, r.s_table)
    kappa = np.interp(s, r.s_path, np.abs(np.gradient(r.yaw_path, r.s_path)))
    assert (v ** 2 * kappa).max() < LAT_ACC * 1.1
    h = 0.5                          # second differences of s(t): a weighted mean of the acceleration
    s_of = lambda x: np.interp(x, r.t_table, r.s_table)       # noqa: E731
    tt = np.arange(h, DEFAULT_S, 0.05)
    a = (s_of(tt + h) - 2 * s_of(tt) + s_of(tt - h)) / h ** 2
    assert a.max() < ACC * 1.05 and a.min() > -DEC * 1.05
    assert np.all(np.diff(s_of(tt)) >= 0)                     # never backwards
    assert t[-1] < r.t_table[-1]                                 # long enough for the drive


def test_seeded_speeds_and_stops(routes):
    v0 = {round(float(routes[s].speed(np.array([1000]))[0]), 1) for s in SEEDS}
    assert len(v0) >= 8                                         # seeded start speeds
    tops = {tuple(town_plan(s, 600.0).tops[:2]) for s in SEEDS}
    assert len(tops) >= 12                                      # seeded per-leg top speeds
    counts = [len(routes[s].stops) for s in SEEDS]
    assert {0, 1, 2} <= set(counts)
    for s in SEEDS:
        r = routes[s]
        for pos, dwell in r.stops:
            at = np.flatnonzero(r.s_table == pos)
            assert len(at) == 2 and np.isclose(np.diff(r.t_table[at])[0], dwell)
            t_mid = r.t_table[at].mean()
            assert r.speed(np.array([int(t_mid * 1e6)]))[0] < 1e-6  # standing still
            assert t_mid < DEFAULT_S                             # inside the drive
    places = {round(p) for s in SEEDS for p, _ in routes[s].stops}
    assert len(places) >= 6


def test_town_params_vary_within_ranges():
    ps = [town_params(s) for s in SEEDS]
    assert len({p.walkers_mean for p in ps}) == len(ps)
    for p in ps:
        assert 1.5 <= p.vehicles_mean <= 4.5 and 0.6 <= p.cyclists_mean <= 2.5
        assert 2.5 <= p.walkers_mean <= 8.0 and 1.0 <= p.standing_per_s <= 3.0
        assert np.isclose(sum(p.furniture_p), 1.0) and min(p.furniture_p) >= 0.05
    assert town_params(3) == town_params(3)


def test_world_follows_the_route_and_the_densities():
    from pipeline.classes import TRAIN_ID as T
    route, world = build_scene(5, 3.0)
    xy = route.xy_yaw(route.t0_us + np.arange(0, 6e6, 2.5e5).astype(np.int64))[:, :2]
    # blocks surround the route: buildings within 60 m of every sampled ego position
    b = world.centre[world.train_id == T["building"]]
    assert np.linalg.norm(xy[:, None] - b[None], axis=2).min(axis=1).max() < 60.0
    # no static object on the ego's path (3 m)
    static = ~np.any(world.vel != 0, axis=1)
    dense = route.xy_path[::20]
    near = np.linalg.norm(world.centre[static][:, None] - dense[None], axis=2).min(axis=1)
    assert near.min() > 2.0
    # a busier town has more walkers on the same kind of route
    lo, hi = sorted(SEEDS, key=lambda s: town_params(s).walkers_mean)[::len(SEEDS) - 1]
    n = [int(np.sum(build_scene(s, 3.0)[1].train_id == T["person"])) for s in (lo, hi)]
    assert n[1] > n[0]


# ------------------------------------------------------------------ a place per seed
def test_utm_origins_are_distinct_towns():
    origins = [poses.utm_origin(s) for s in range(0, 301)]
    assert len(set(origins)) == len(origins)
    o = np.array(origins)
    assert np.all(np.mod(o, 1000.0) == 0)                       # the street grid stays on round numbers
    assert o[:, 1].min() >= 166_000 and o[:, 1].max() <= 834_000
    gaps = np.abs(o[:, None] - o[None])
    np.fill_diagonal(gaps[..., 0], np.inf)
    reach = 2 * (GRID_REACH_BLOCKS * BLOCK_PITCH_M + 100.0)
    assert np.all((gaps[..., 0] > reach) | (gaps[..., 1] > reach))
    lat, lon = poses.utm_to_latlon(o[:, 0], o[:, 1])
    assert lat.min() > 48 and lat.max() < 56 and lon.min() > -9 and lon.max() < 3
    assert poses.utm_origin(1) == (5_745_000.0, 620_000.0)    # next to Oxford
    assert poses.utm_origin(-1)[0] < poses.UTM_ORIGIN[0]
    with pytest.raises(ValueError):
        poses.utm_origin(10_000)


def test_drives_never_share_a_split_square(routes):
    T_ins = calib.T_vehicle_sensor("ins")
    ts = np.arange(0, int(DEFAULT_S * 1e6), 100_000, dtype=np.int64)
    squares = {}
    for s in (0, 1, 2, 3):
        ins = poses.ins_columns(routes[s], ts, T_ins, s)
        squares[s] = {square_of(n, e, 50.0, 25.0) for n, e in zip(ins["northing"], ins["easting"])}
        assert len(squares[s]) >= 5
    for a in squares:
        for b in squares:
            if a < b:
                assert not squares[a] & squares[b], (a, b)


# ------------------------------------------------------------------ a whole (tiny) drive
@pytest.fixture(scope="module")
def tiny_seed3(tmp_path_factory):
    from pipeline.sim.drive import simulate
    root = tmp_path_factory.mktemp("town3")
    return simulate(root / "sim-tiny-3", preset="tiny", seed=3, progress=False)


def test_tiny_drive_of_another_town_is_valid(tiny_seed3):
    from pipeline.robotcar import Sequence, load_radar, read_ins
    seq = Sequence(tiny_seed3)
    info = json.loads((tiny_seed3 / "sim" / "info.json").read_text())
    assert info["seed"] == 3 and info["utm_origin"] == list(poses.utm_origin(3))
    for t in seq.timestamps("radar"):
        assert load_radar(seq.path("radar", t)).power.shape == (400, 3768)
    ins = read_ins(tiny_seed3 / "gps" / "ins.csv")
    traj = np.genfromtxt(tiny_seed3 / "sim" / "trajectory.csv", delimiter=",", names=True)
    route, _ = build_scene(3, info["seconds"])
    want = poses.ins_columns(route, np.asarray(ins["timestamp"], np.int64), calib.T_vehicle_sensor("ins"), 3)
    np.testing.assert_allclose(ins["northing"], want["northing"], atol=1e-6)
    np.testing.assert_allclose(ins["easting"], want["easting"], atol=1e-6)
    # the world frame stays local; only the INS follows the town
    assert np.abs(traj["x"]).max() < 3000 and np.abs(traj["y"]).max() < 3000
    assert np.abs(np.asarray(ins["northing"]) - info["utm_origin"][0]).max() < 3000
    chain = seq.pose_chain("ins")
    q = np.linspace(chain.start, chain.end, 20).astype(np.int64)
    moved = chain.relative(np.full(q.shape, chain.start), q)[-1, :3, 3]
    assert np.linalg.norm(moved) > 3.0
    world = json.loads((tiny_seed3 / "sim" / "world.json").read_text())
    assert len(world["objects"]) == len(build_scene(3, info["seconds"])[1].nv)


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_another_town_is_the_same_on_two_workers(tiny_seed3, tmp_path):
    """Each worker process rebuilds the seeded route and town: the drive is byte-identical."""
    from pipeline.sim.drive import simulate
    two = simulate(tmp_path / "sim-tiny-3", preset="tiny", seed=3, progress=False, workers=2)
    assert _tree_digest(two) == _tree_digest(tiny_seed3)
