"""Write -> read round trips on random data for every file format, and a FormatError naming
the file for every kind of bad input."""

from __future__ import annotations

import zlib

import cv2
import numpy as np
import pytest

from pipeline.errors import FormatError
from pipeline.geometry import se3_from_xyzrpy
from pipeline.robotcar import (INS_COLUMNS, RADAR_ODOMETRY_COLUMNS, VO_COLUMNS, RadarScan,
                               VelodyneRaw, load_extrinsics, load_radar, load_velodyne_bin,
                               load_velodyne_raw, read_ins, read_radar_odometry, read_timestamps,
                               read_vo, save_extrinsics, save_radar, save_velodyne_bin,
                               save_velodyne_raw, velodyne_raw_to_points, write_ins,
                               write_radar_odometry, write_timestamps, write_vo, HDL32E_ELEVATIONS)
from pipeline.robotcar.radar import decode_radar


def random_scan(rng, valid_bytes=None):
    ts = np.sort(rng.integers(1_500_000_000_000_000, 1_600_000_000_000_000, 400)).astype(np.int64)
    enc = rng.integers(0, 5600, 400).astype(np.uint16)
    vb = valid_bytes if valid_bytes is not None else rng.choice([0, 255], 400).astype(np.uint8)
    power = rng.integers(0, 256, (400, 3768), dtype=np.uint8)
    return RadarScan(ts, enc, vb == 255, power, valid_byte=vb)


# ---------------------------------------------------------------------------- radar
def test_radar_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    scan = random_scan(rng)
    path = save_radar(tmp_path / "radar" / f"{scan.timestamp}.png", scan)
    back = load_radar(path)
    for f in ("timestamps", "encoder", "valid", "power", "valid_byte"):
        np.testing.assert_array_equal(getattr(back, f), getattr(scan, f))
    assert back.timestamps.dtype == np.int64 and back.encoder.dtype == np.uint16
    assert back.power.dtype == np.uint8 and back.valid.dtype == bool
    np.testing.assert_allclose(back.azimuths, scan.encoder / 5600 * 2 * np.pi)
    # independent decode of the written pixels
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.shape == (400, 3779)
    np.testing.assert_array_equal(raw[:, 11:], scan.power)
    np.testing.assert_array_equal(raw[:, 10], scan.valid_byte)
    for i in (0, 17, 399):
        assert int.from_bytes(raw[i, 0:8].tobytes(), "little", signed=True) == scan.timestamps[i]
        assert int.from_bytes(raw[i, 8:10].tobytes(), "little") == scan.encoder[i]


def test_radar_odd_valid_bytes_survive_and_default_flags(tmp_path):
    rng = np.random.default_rng(1)
    vb = rng.choice([0, 3, 128, 254, 255], 400).astype(np.uint8)
    scan = random_scan(rng, vb)
    back = load_radar(save_radar(tmp_path / "a.png", scan))
    np.testing.assert_array_equal(back.valid_byte, vb)
    # a scan built without raw bytes writes 255 / 0
    plain = RadarScan(scan.timestamps, scan.encoder, scan.valid, scan.power)
    back = load_radar(save_radar(tmp_path / "b.png", plain))
    np.testing.assert_array_equal(back.valid_byte, np.where(scan.valid, 255, 0))


def test_radar_bad_files(tmp_path):
    rng = np.random.default_rng(2)
    good = save_radar(tmp_path / "good.png", random_scan(rng))
    data = good.read_bytes()
    trunc = tmp_path / "trunc.png"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match="trunc.png.*(truncated|decoded)"):
        load_radar(trunc)
    wrong = tmp_path / "wrong.png"
    cv2.imwrite(str(wrong), np.zeros((400, 3000), np.uint8))
    with pytest.raises(FormatError, match=r"wrong.png.*400 x 3779.*400 x 3000"):
        load_radar(wrong)
    colour = tmp_path / "colour.png"
    cv2.imwrite(str(colour), np.zeros((400, 3779, 3), np.uint8))
    with pytest.raises(FormatError, match="colour.png.*single-channel"):
        load_radar(colour)
    deep = tmp_path / "deep.png"
    cv2.imwrite(str(deep), np.zeros((400, 3779), np.uint16))
    with pytest.raises(FormatError, match="deep.png.*8-bit"):
        load_radar(deep)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png at all")
    with pytest.raises(FormatError, match="junk.png.*not a PNG"):
        load_radar(junk)
    with pytest.raises(FormatError, match="missing.png.*does not exist"):
        load_radar(tmp_path / "missing.png")
    with pytest.raises(FormatError, match="x.png.*single-channel"):
        decode_radar(np.zeros((400, 3779, 3), np.uint8), "x.png")


# ---------------------------------------------------------------------------- velodyne
def test_velodyne_bin_round_trip_and_planar_layout(tmp_path):
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(5000, 3)).astype(np.float32) * 30
    inten = rng.integers(0, 102, 5000).astype(np.float32)
    path = save_velodyne_bin(tmp_path / "v" / "1.bin", pts, inten)
    p, i = load_velodyne_bin(path)
    np.testing.assert_array_equal(p, pts)
    np.testing.assert_array_equal(i, inten)
    assert p.dtype == np.float32 and p.shape == (5000, 3) and p.flags.writeable
    raw = np.fromfile(path, "<f4")
    np.testing.assert_array_equal(raw[:5000], pts[:, 0])      # all x first (planar)
    np.testing.assert_array_equal(raw[15000:], inten)
    p0, i0 = load_velodyne_bin(save_velodyne_bin(tmp_path / "empty.bin", np.zeros((0, 3)), np.zeros(0)))
    assert p0.shape == (0, 3) and i0.shape == (0,)


def test_velodyne_bin_bad_size(tmp_path):
    bad = tmp_path / "short.bin"
    bad.write_bytes(b"\x00" * 36)
    with pytest.raises(FormatError, match=r"short.bin.*36 bytes.*multiple of 16"):
        load_velodyne_bin(bad)
    with pytest.raises(FormatError, match="absent.bin"):
        load_velodyne_bin(tmp_path / "absent.bin")


def random_raw(rng, n=700):
    ranges = rng.integers(0, 65536, (32, n)).astype(np.uint16)
    ranges[rng.random((32, n)) < 0.1] = 0
    return VelodyneRaw(intensity=rng.integers(0, 256, (32, n)).astype(np.uint8), ranges=ranges,
                       azimuth=rng.integers(0, 36000, n).astype(np.uint16),
                       timestamps=np.sort(rng.integers(1.5e15, 1.6e15, n)).astype(np.int64))


def test_velodyne_raw_round_trip_and_byte_layout(tmp_path):
    rng = np.random.default_rng(4)
    raw = random_raw(rng)
    path = save_velodyne_raw(tmp_path / "1.png", raw)
    back = load_velodyne_raw(path)
    for f in ("intensity", "ranges", "azimuth", "timestamps"):
        np.testing.assert_array_equal(getattr(back, f), getattr(raw, f))
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img.shape == (106, 700)
    c, k = 123, 7
    assert int(img[32 + 2 * k, c]) + 256 * int(img[33 + 2 * k, c]) == raw.ranges[k, c]
    assert int(img[96, c]) + 256 * int(img[97, c]) == raw.azimuth[c]
    assert int.from_bytes(img[98:106, c].tobytes(), "little", signed=True) == raw.timestamps[c]


def test_velodyne_raw_to_points_geometry():
    rng = np.random.default_rng(5)
    raw = random_raw(rng, 300)
    raw.ranges[:, :5] = 400                      # 0.8 m: below the 1 m minimum
    pts, inten, ts = velodyne_raw_to_points(raw)
    r = raw.ranges.astype(float) * 0.002
    valid = r > 1.0
    assert pts.shape == (valid.sum(), 3) and pts.dtype == np.float32
    laser, col = np.nonzero(valid)               # SDK order: laser-major
    np.testing.assert_array_equal(ts, raw.timestamps[col])
    np.testing.assert_array_equal(inten, raw.intensity[laser, col])
    xy = np.hypot(pts[:, 0], pts[:, 1])
    elev = np.arctan2(pts[:, 2] + 0.090805, xy)
    np.testing.assert_allclose(elev, HDL32E_ELEVATIONS[laser], atol=2e-5)
    np.testing.assert_allclose(np.hypot(xy, pts[:, 2] + 0.090805), r[valid], rtol=1e-5)
    az = np.deg2rad(raw.azimuth[col] / 100.0)
    # azimuth 0 points along -y (x = sin(az) xy, y = -cos(az) xy)
    np.testing.assert_allclose(np.arctan2(pts[:, 0], -pts[:, 1]),
                               np.angle(np.exp(1j * az)), atol=1e-4)


def test_load_velodyne_reads_either_form(tmp_path):
    from pipeline.robotcar import load_velodyne

    raw = random_raw(np.random.default_rng(8), 200)
    png = save_velodyne_raw(tmp_path / "5.png", raw)
    pts, inten = load_velodyne(png)
    ref_pts, ref_int, _ = velodyne_raw_to_points(raw)
    np.testing.assert_array_equal(pts, ref_pts)
    np.testing.assert_array_equal(inten, ref_int)
    b = save_velodyne_bin(tmp_path / "5.bin", pts, inten)
    np.testing.assert_array_equal(load_velodyne(b)[0], pts)


def test_velodyne_raw_bad_files(tmp_path):
    bad = tmp_path / "rows.png"
    cv2.imwrite(str(bad), np.zeros((100, 50), np.uint8))
    with pytest.raises(FormatError, match=r"rows.png.*106 rows.*\(100, 50\)"):
        load_velodyne_raw(bad)
    good = save_velodyne_raw(tmp_path / "g.png", random_raw(np.random.default_rng(6)))
    t = tmp_path / "t.png"
    t.write_bytes(good.read_bytes()[:-40])
    with pytest.raises(FormatError, match="t.png"):
        load_velodyne_raw(t)


# ---------------------------------------------------------------------------- timestamps
def _assert_refused(read, path, text: str, match: str) -> None:
    """``read`` of a file holding ``text`` raises FormatError with a message matching ``match``."""
    path.write_text(text)
    with pytest.raises(FormatError, match=match):
        read(path)


def test_timestamps_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(7)
    ts = np.sort(rng.integers(1.5e15, 1.6e15, 300)).astype(np.int64)
    path = write_timestamps(tmp_path / "radar.timestamps", ts)
    np.testing.assert_array_equal(read_timestamps(path), ts)
    assert path.read_text().splitlines()[0] == f"{ts[0]} 1"
    (tmp_path / "one.timestamps").write_text("5\n\n7 1\n")
    np.testing.assert_array_equal(read_timestamps(tmp_path / "one.timestamps"), [5, 7])
    _assert_refused(read_timestamps, tmp_path / "junk.timestamps",
                    "1547131046353776 1\n1547131046606586 1\nhello world\n", r"junk.timestamps: line 3.*hello world")
    _assert_refused(read_timestamps, tmp_path / "many.timestamps", "1 1\n2 1 3\n", "many.timestamps: line 2")
    _assert_refused(read_timestamps, tmp_path / "float.timestamps", "1.5 1\n", "float.timestamps: line 1")


# ---------------------------------------------------------------------------- extrinsics
@pytest.mark.parametrize("sensor", ["radar", "velodyne_left", "ins", "mono_left", "stereo", "lms_front"])
def test_extrinsics_round_trip(tmp_path, sensor):
    rng = np.random.default_rng(zlib.crc32(sensor.encode()))
    v = rng.uniform(-3, 3, 6)
    v[4] = rng.uniform(-1.5, 1.5)
    T = se3_from_xyzrpy(v)
    save_extrinsics(tmp_path, sensor, T)
    np.testing.assert_allclose(load_extrinsics(tmp_path, sensor), T, atol=1e-12)
    text = (tmp_path / f"{sensor}.txt").read_text().split()
    stored = se3_from_xyzrpy(np.array([float(x) for x in text]))
    if sensor in ("mono_left", "stereo"):      # cameras store T_camera_vehicle
        np.testing.assert_allclose(stored @ T, np.eye(4), atol=1e-12)
    else:
        np.testing.assert_allclose(stored, T, atol=1e-12)


def test_extrinsics_bad_files(tmp_path):
    (tmp_path / "radar.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(FormatError, match=r"radar.txt.*6 values.*got 5"):
        load_extrinsics(tmp_path, "radar")
    (tmp_path / "ins.txt").write_text("1 2 3 a b c\n")
    with pytest.raises(FormatError, match="ins.txt.*non-numeric"):
        load_extrinsics(tmp_path, "ins")
    with pytest.raises(FormatError, match="velodyne_right.txt.*does not exist"):
        load_extrinsics(tmp_path, "velodyne_right")


# ---------------------------------------------------------------------------- pose csvs
def random_ins(rng, n=200):
    cols = {c: rng.normal(size=n) * 1e3 for c in INS_COLUMNS}
    cols["timestamp"] = np.sort(rng.integers(1.5e15, 1.6e15, n)).astype(np.int64)
    cols["ins_status"] = np.array(["INS_SOLUTION_GOOD"] * n)
    cols["utm_zone"] = np.array(["30U"] * n)
    cols["northing"] = 5.7e6 + rng.random(n) * 1e3          # large values: precision matters
    cols["latitude"] = 51.76 + rng.random(n) * 1e-3
    cols["roll"] = np.full(n, 1e-17)                          # tiny and subnormal-ish values
    cols["pitch"][:3] = [0.1, -0.0, 5e-324]
    return cols


def random_relative(rng, columns, n=100):
    ts = np.cumsum(rng.integers(60_000, 70_000, n + 1)).astype(np.int64) + 1_547_000_000_000_000
    cols = {c: rng.normal(size=n) for c in columns}
    cols["source_timestamp"] = ts[1:]
    cols["destination_timestamp"] = ts[:-1]
    if "source_radar_timestamp" in columns:
        cols["source_radar_timestamp"] = ts[1:]
        cols["destination_radar_timestamp"] = ts[:-1]
    return cols


@pytest.mark.parametrize("kind", ["ins", "vo", "radar_odometry"])
def test_pose_csv_round_trips_exactly(tmp_path, kind):
    rng = np.random.default_rng(8)
    write, read, cols = {
        "ins": (write_ins, read_ins, random_ins(rng)),
        "vo": (write_vo, read_vo, random_relative(rng, VO_COLUMNS)),
        "radar_odometry": (write_radar_odometry, read_radar_odometry,
                           random_relative(rng, RADAR_ODOMETRY_COLUMNS)),
    }[kind]
    path = write(tmp_path / f"{kind}.csv", cols)
    back = read(path)
    assert list(back) == list(cols)
    for c, v in cols.items():
        assert back[c].dtype.kind == np.asarray(v).dtype.kind, c
        np.testing.assert_array_equal(back[c], v)               # bit-exact floats
        if back[c].dtype.kind == "f":
            assert back[c].tobytes() == np.asarray(v, np.float64).tobytes(), c
    header = path.read_text().splitlines()[0]
    expected = {"ins": INS_COLUMNS, "vo": VO_COLUMNS, "radar_odometry": RADAR_ODOMETRY_COLUMNS}[kind]
    assert header == ",".join(expected)


def test_pose_csv_errors(tmp_path):
    _assert_refused(read_ins, tmp_path / "ins.csv", "timestamp,northing,easting\n1,2,3\n",
                    r"ins.csv.*lacks column\(s\) ins_status, latitude")
    v = tmp_path / "vo.csv"
    head = ",".join(VO_COLUMNS) + "\n"
    _assert_refused(read_vo, v, head + "2,1,0,0,0,0,0,0\n3,2,0,0,x,0,0,0\n",
                    r"vo.csv: line 3, column 'z'.*'x' is not a number")
    _assert_refused(read_vo, v, head + "2,1,0,0,0,0,0\n", r"vo.csv: line 2: 7 fields")
    _assert_refused(read_vo, v, head + "2.5,1,0,0,0,0,0,0\n", r"line 2, column 'source_timestamp'.*not an integer")
    _assert_refused(read_radar_odometry, tmp_path / "empty.csv", "", "empty.csv.*empty")
    with pytest.raises(ValueError):
        write_vo(tmp_path / "w.csv", {"x": [1.0]})
