"""ShardDataset: every sample once per epoch over workers, flips that keep input, label (and
truth) together, reproducible order, and clear errors."""

from __future__ import annotations

from collections import Counter

import h5py
import numpy as np
import pytest
import torch

from model.data import ShardDataset, flip_all, make_loader
from pipeline.errors import FormatError
from test_model_support import label_mod7, make_dataset, truth_shifted


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    # 3 train shards of 4 + one of 2 (a short last shard), 2 val shards.
    return make_dataset(tmp_path_factory.mktemp("shards"), {"train": 14, "val": 5}, size=32, per_shard=4)


def epoch_samples(ds: ShardDataset, workers: int, batch_size: int = 3):
    """(ids, orientations, radar, labels) of one epoch through a DataLoader."""
    ids, orient, radars, labels = [], [], [], []
    for x, y in make_loader(ds, batch_size, workers):
        assert x.dtype == torch.float32 and x.shape[1:] == (3, 32, 32)
        assert y.dtype == torch.int64 and y.shape == (x.shape[0], 32, 32)
        r = torch.round(x * 255).to(torch.uint8).numpy()
        for radar, lab in zip(r, y.numpy()):
            ids.append(int(radar[2, 0, 0]))
            # channel 1 = (2*row + col) % 256 before flips: which corner holds 0 tells the flip.
            orient.append((bool(radar[1, 0, 31] == 0 or radar[1, 31, 31] == 0),   # h-flipped
                           bool(radar[1, 31, 0] == 0 or radar[1, 31, 31] == 0)))  # v-flipped
            radars.append(radar)
            labels.append(lab)
    return ids, orient, radars, labels


@pytest.mark.parametrize("workers", [0, 2])
def test_each_sample_once_per_epoch_and_flipped_label_matches(tiny, workers):
    ds = ShardDataset(tiny, "train", seed=3)
    assert len(ds) == 14
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        ids, orient, radars, labels = epoch_samples(ds, workers)
        assert sorted(ids) == list(range(14)), f"epoch {epoch}: {Counter(ids)}"
        for radar, lab in zip(radars, labels):
            assert np.array_equal(lab, label_mod7(radar[0]).astype(np.int64))
        assert any((lab == 255).any() for lab in labels)   # ignore pixels survive the flips
        assert len(set(orient)) > 1, "flips never happen (or always)"


def test_order_and_flips_reproducible_across_worker_counts(tiny):
    ds = ShardDataset(tiny, "train", seed=5)
    ds.set_epoch(2)
    a = epoch_samples(ds, 0)
    b = epoch_samples(ds, 2)
    # Same per-sample flips whatever the worker count (order differs: workers interleave).
    flips_a = dict(zip(a[0], a[1]))
    flips_b = dict(zip(b[0], b[1]))
    assert flips_a == flips_b
    again = epoch_samples(ds, 0)
    assert again[0] == a[0] and all(np.array_equal(p, q) for p, q in zip(again[2], a[2]))
    ds.set_epoch(3)
    other = epoch_samples(ds, 0)
    assert other[0] != a[0] or dict(zip(other[0], other[1])) != flips_a


def test_unshuffled_unflipped_reads_shards_in_file_order(tiny):
    ds = ShardDataset(tiny, "val", shuffle=False, flips=False)
    ids, orient, _, _ = epoch_samples(ds, 0)
    assert ids == list(range(14, 19))
    assert set(orient) == {(False, False)}


@pytest.mark.filterwarnings("ignore:This DataLoader will create")
def test_fewer_shards_than_workers_is_a_clear_error(tiny):
    ds = ShardDataset(tiny, "val")            # 2 shards
    with pytest.raises(ValueError, match="2 shard.*3 DataLoader worker"):
        make_loader(ds, 2, 3)
    # Iterating anyway (a DataLoader built without the check) fails instead of hanging.
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=3)
    with pytest.raises(Exception, match="each reader needs at least one shard"):
        list(loader)


def test_empty_split_yields_nothing(tiny):
    ds = ShardDataset(tiny, "test")
    assert len(ds) == 0 and list(make_loader(ds, 2, 2)) == []


def test_bad_shard_is_a_format_error(tmp_path):
    root = make_dataset(tmp_path, {"train": 4}, size=32, per_shard=4)
    with h5py.File(root / "train-00000-of-00001.h5", "a") as f:
        del f["label"]
    with pytest.raises(FormatError, match="train-00000-of-00001.h5.*'label'"):
        list(ShardDataset(root, "train"))
    with pytest.raises(FormatError, match="manifest.json"):
        ShardDataset(tmp_path / "nowhere", "train")


def test_ranks_split_the_shards_between_them(tiny, monkeypatch):
    import model.data as data_mod

    per_rank = []
    for rank in (0, 1):
        monkeypatch.setattr(data_mod, "rank_and_world", lambda rank=rank: (rank, 2))
        ds = ShardDataset(tiny, "train", seed=7)
        ds.set_epoch(4)
        per_rank.append(epoch_samples(ds, 0)[0])
    assert not set(per_rank[0]) & set(per_rank[1])
    assert sorted(per_rank[0] + per_rank[1]) == list(range(14))


@pytest.mark.parametrize("workers", [0, 2])
def test_truth_is_yielded_and_flipped_with_radar_and_label(tmp_path, workers):
    root = make_dataset(tmp_path, {"train": 10}, size=32, per_shard=4, truth_fn=truth_shifted)
    # Training reads stay (radar, label) even when the dataset has truth.
    assert all(len(batch) == 2 for batch in make_loader(ShardDataset(root, "train"), 3, 0))
    ds = ShardDataset(root, "train", seed=1, with_truth=True)
    ids, orientations = [], set()
    for x, y, t in make_loader(ds, 3, workers):
        assert t.dtype == torch.int64 and t.shape == y.shape
        for radar, lab, truth in zip(torch.round(x * 255).to(torch.uint8).numpy(), y.numpy(), t.numpy()):
            ids.append(int(radar[2, 0, 0]))
            orientations.add((bool(radar[1, 0, 31] == 0 or radar[1, 31, 31] == 0),
                              bool(radar[1, 31, 0] == 0 or radar[1, 31, 31] == 0)))
            assert np.array_equal(lab, label_mod7(radar[0]))
            assert np.array_equal(truth, truth_shifted(radar[0]))
            assert not np.array_equal(truth, lab)
    assert sorted(ids) == list(range(10)) and len(orientations) > 1


def test_with_truth_needs_a_dataset_with_truth(tmp_path):
    plain = make_dataset(tmp_path, {"test": 4}, size=32, per_shard=4)
    with pytest.raises(FormatError, match=r"manifest.json: the dataset has no truth"):
        ShardDataset(plain, "test", with_truth=True)
    root = make_dataset(tmp_path, {"test": 4}, size=32, per_shard=4, truth_fn=truth_shifted, name="t")
    with h5py.File(root / "test-00000-of-00001.h5", "a") as f:
        del f["truth"]
    with pytest.raises(FormatError, match="test-00000-of-00001.h5: no 'truth' dataset"):
        list(ShardDataset(root, "test", with_truth=True))


def find_window(whole: np.ndarray, window: np.ndarray) -> list[tuple[bool, bool, int, int]]:
    """Every (hflip, vflip, row, col) at which ``window`` (C, k, k) is a crop of ``whole`` flipped."""
    k = window.shape[-1]
    hits = []
    for h in (False, True):
        for v in (False, True):
            flipped = flip_all((whole,), h, v)[0]
            for r in range(whole.shape[-2] - k + 1):
                for c in range(whole.shape[-1] - k + 1):
                    if np.array_equal(flipped[..., r:r + k, c:c + k], window):
                        hits.append((h, v, r, c))
    return hits


@pytest.mark.parametrize("workers", [0, 2])
def test_crops_are_windows_of_the_flipped_sample_with_their_own_label_and_truth(tmp_path, workers):
    root = make_dataset(tmp_path, {"train": 10}, size=32, per_shard=4, truth_fn=truth_shifted)
    plain = ShardDataset(root, "train", shuffle=False, flips=False)     # every sample as stored
    whole = {int(r[2, 0, 0]): r for shard in plain.shards for r, _ in plain.iter_shard(shard)}
    ds = ShardDataset(root, "train", seed=4, with_truth=True, crop=16)
    corners, seen = set(), []
    for x, y, t in make_loader(ds, 3, workers):
        assert x.shape[1:] == (3, 16, 16) and y.shape[1:] == (16, 16) and t.shape == y.shape
        for radar, lab, truth in zip(torch.round(x * 255).to(torch.uint8).numpy(), y.numpy(), t.numpy()):
            sid = int(radar[2, 0, 0])
            seen.append(sid)
            hits = find_window(whole[sid], radar)
            assert hits, f"sample {sid}: the crop is no window of the sample"
            corners.update((r, c) for _, _, r, c in hits)
            assert np.array_equal(lab, label_mod7(radar[0])) and np.array_equal(truth, truth_shifted(radar[0]))
    assert sorted(seen) == list(range(10))
    assert len(corners) > 3, "crops do not move"
    # The same windows whatever the worker count, another set next epoch.
    def windows(epoch: int, n_workers: int) -> dict[int, bytes]:
        ds.set_epoch(epoch)
        return {int(r[2, 0, 0]): r.tobytes() for x, *_ in make_loader(ds, 3, n_workers)
                for r in torch.round(x * 255).to(torch.uint8).numpy()}
    assert windows(1, 0) == windows(1, 2) != windows(2, 0)


def test_a_crop_larger_than_the_samples_is_a_clear_error(tmp_path):
    root = make_dataset(tmp_path, {"train": 4}, size=32, per_shard=4)
    with pytest.raises(FormatError, match=r"train-00000-of-00001.h5.*32 x 32 px, smaller than train.crop_px = 48"):
        list(ShardDataset(root, "train", crop=48))
