"""The oracle's object erasure (pipeline/stages/oracle_erase.py): its objects are cv2's
components, off is the old oracle bit for bit, erased objects take the nearest kept label,
and the chance falls with area as documented."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.classes import TRAIN_ID
from pipeline.stages import oracle, oracle_erase
from pipeline.stages.oracle_swaps import swap_objects

POLE, BUILDING, SKY, ROAD, CAR, PERSON = (TRAIN_ID[n] for n in ("pole", "building", "sky", "road", "car", "person"))
_MIX = np.array([0, 1, 2, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 17, 18, 255], np.uint8)


def _blocky(rng: np.random.Generator) -> np.ndarray:
    """Random label image: random classes on a random coarse grid, upsampled (objects of many
    sizes, touching each other and the border)."""
    h, w = int(rng.integers(3, 30)), int(rng.integers(3, 30))
    small = rng.choice(_MIX, size=(h, w))
    fy, fx = int(rng.integers(1, 6)), int(rng.integers(1, 6))
    return np.ascontiguousarray(np.repeat(np.repeat(small, fy, 0), fx, 1))


def _component_image(label: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Component id + 1 of every erasable pixel (0 elsewhere), areas, classes."""
    runs, comp, area, cls = oracle_erase.objects(label)
    img = np.zeros(label.shape, np.int64)
    row, start, end = runs[:3]
    for r in range(row.size):
        img[row[r], start[r]:end[r]] = comp[r] + 1
    return img, area, cls


@pytest.mark.parametrize("seed", range(6))
def test_objects_are_cv2_components_in_raster_order(seed):
    rng = np.random.default_rng(seed)
    for _ in range(8):
        lab = _blocky(rng)
        img, area, cls = _component_image(lab)
        erasable = np.isin(lab, oracle_erase.ERASE_CLASSES)
        assert np.array_equal(img > 0, erasable)
        for c in oracle_erase.ERASE_CLASSES:
            n, cv = cv2.connectedComponents((lab == c).astype(np.uint8), connectivity=8)
            ours = img[lab == c]
            theirs = cv[lab == c]
            assert len(np.unique(ours)) == n - 1 == int((cls == c).sum())
            # the same partition: each of our components is exactly one of cv2's
            pairs = np.unique(np.stack([ours, theirs]), axis=1)
            assert pairs.shape[1] == n - 1
        assert np.array_equal(np.bincount(img.ravel())[1:], area)
        first = [np.flatnonzero(img.ravel() == k + 1)[0] for k in range(area.size)]
        assert first == sorted(first)                      # ids follow the first pixels' raster order


@pytest.mark.parametrize("seed", range(4))
def test_off_is_the_old_oracle_bit_for_bit_and_draws_nothing(seed):
    rng = np.random.default_rng(seed)
    for i in range(6):
        lab = _blocky(rng)
        kw = dict(bloat_px=int(rng.integers(0, 4)), edge_fraction=float(rng.random()),
                  swap_prob=float(rng.random()))
        got_rng, old_rng = np.random.default_rng([seed, i]), np.random.default_rng([seed, i])
        got = oracle.corrupt(lab, rng=got_rng, erase_prob=0.0, erase_area_px=int(rng.integers(0, 500)), **kw)
        old = swap_objects(lab, kw["swap_prob"], old_rng)       # the composition before erasure
        old = oracle.edge_noise(oracle.bloat_thin(old, kw["bloat_px"]), kw["edge_fraction"], old_rng)
        assert np.array_equal(got, old)
        assert got_rng.bit_generator.state == old_rng.bit_generator.state
    g = np.random.default_rng(1)
    before = g.bit_generator.state
    assert oracle_erase.erase_objects(lab, 0.0, g) is lab and g.bit_generator.state == before


def test_a_small_pole_on_a_building_becomes_building():
    lab = np.full((60, 60), BUILDING, np.uint8)
    lab[40:] = ROAD
    lab[10:30, 20:23] = POLE
    out = oracle_erase.erase_objects(lab, 1.0, np.random.default_rng(0))
    assert (out[10:30, 20:23] == BUILDING).all()
    assert np.array_equal(out[lab != POLE], lab[lab != POLE])
    assert (lab[10:30, 20:23] == POLE).all()                  # the input is not written


def test_a_pole_across_sky_and_building_takes_each_side():
    lab = np.full((60, 40), SKY, np.uint8)
    lab[30:] = BUILDING
    lab[5:55, 18:21] = POLE
    out = oracle_erase.erase_objects(lab, 1.0, np.random.default_rng(0))
    assert (out[5:29, 18:21] == SKY).all() and (out[31:55, 18:21] == BUILDING).all()


def test_a_big_object_stays_where_small_ones_go():
    lab = np.full((200, 400), ROAD, np.uint8)
    lab[20:120, 20:120] = PERSON                               # 10,000 px: chance 1 * 100 / 10,000
    for k in range(40):
        y, x = 140 + 12 * (k // 20), 150 + 12 * (k % 20)
        lab[y:y + 5, x:x + 5] = PERSON                        # 25 px: chance 1
    erased_big = 0
    for seed in range(200):
        out = oracle_erase.erase_objects(lab, 1.0, np.random.default_rng(seed), area_px=100)
        assert not (out[140:200, 150:400] == PERSON).any()
        erased_big += bool((out[20:120, 20:120] == ROAD).all())
        assert (out[20:120, 20:120] == PERSON).all() or (out[20:120, 20:120] == ROAD).all()
    assert 0 <= erased_big <= 8                                # expected 2 of 200


def test_the_erased_share_follows_the_chance():
    lab = np.full((300, 300), BUILDING, np.uint8)
    for k in range(400):
        y, x = 2 + 15 * (k // 20), 2 + 15 * (k % 20)
        lab[y:y + 8, x:x + 2] = POLE
    out = oracle_erase.erase_objects(lab, 0.3, np.random.default_rng(4))
    share = 1 - (out == POLE).sum() / (lab == POLE).sum()
    assert abs(share - 0.3) < 0.08                             # 400 objects: sd 0.023
    assert np.array_equal(out, oracle_erase.erase_objects(lab, 0.3, np.random.default_rng(4)))
    assert not np.array_equal(out, oracle_erase.erase_objects(lab, 0.3, np.random.default_rng(5)))


def test_erase_chance():
    area = np.array([1, 50, 100, 400, 10_000])
    assert np.allclose(oracle_erase.erase_chance(area, 0.8, 100), [0.8, 0.8, 0.8, 0.2, 0.008])
    assert np.allclose(oracle_erase.erase_chance(area, 0.5, 0), 0.5)


def _city_block_distance(erased: np.ndarray) -> np.ndarray:
    """Steps from each erased pixel to the nearest kept one through erased pixels (4-neighbour);
    0 for kept pixels, -1 where no kept pixel is reached."""
    dist = np.where(erased, -1, 0)
    frontier, d = ~erased, 0
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    while True:
        d += 1
        grown = cv2.dilate(frontier.astype(np.uint8), cross, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
        new = grown & (dist < 0)
        if not new.any():
            return dist
        dist[new] = d
        frontier = new


@pytest.mark.parametrize("seed", range(5))
def test_every_erased_pixel_takes_the_label_of_a_nearest_kept_pixel(seed):
    rng = np.random.default_rng(seed)
    for _ in range(6):
        lab = _blocky(rng)
        lab[0, :] = ROAD                                       # a kept pixel reaches every region
        out = oracle_erase.erase_objects(lab, 1.0, np.random.default_rng(seed))
        erased = np.isin(lab, oracle_erase.ERASE_CLASSES)
        assert np.array_equal(out[~erased], lab[~erased])
        assert not np.isin(out, oracle_erase.ERASE_CLASSES).any()   # every object went (prob 1)
        dist = _city_block_distance(erased)
        assert (dist >= 0).all()
        # a pixel at distance d has a 4-neighbour at d - 1 with its new label: the label came
        # along a shortest path from a kept pixel
        H, W = lab.shape
        for i, j in zip(*np.nonzero(erased)):
            d = dist[i, j]
            ok = any(0 <= i + di < H and 0 <= j + dj < W and dist[i + di, j + dj] == d - 1
                     and out[i + di, j + dj] == out[i, j]
                     for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)))
            assert ok, (i, j, d)


def test_kept_classes_never_change_and_inplace_writes_the_input():
    rng = np.random.default_rng(3)
    lab = _blocky(rng)
    lab[:2] = CAR
    work = lab.copy()
    out = oracle_erase.erase_objects(work, 1.0, np.random.default_rng(0), inplace=True)
    assert out is work
    kept = ~np.isin(lab, oracle_erase.ERASE_CLASSES)
    assert np.array_equal(out[kept], lab[kept])
    assert (out[lab == CAR] == CAR).all()


def test_an_image_of_one_erasable_object_is_left_as_it_is():
    lab = np.full((20, 30), POLE, np.uint8)                   # no kept pixel to fill from
    assert np.array_equal(oracle_erase.erase_objects(lab, 1.0, np.random.default_rng(0)), lab)


def test_erasable_table_refuses_255():
    with pytest.raises(ValueError, match="0..254"):
        oracle_erase.erasable_table((5, 255))
