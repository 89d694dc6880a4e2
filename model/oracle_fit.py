"""Calibrate the oracle segmenter against a real network: choose ``oracle_bloat_px``,
``oracle_edge_noise``, ``oracle_swap_prob``, ``oracle_erase_prob`` and ``oracle_erase_area_px``
so that the oracle's confusion on held-out images matches the network's, and say how close
it gets.

Why: on synthetic drives stage 1 defaults to the oracle (the simulator's truth with seeded
noise). It stands for a real network only if its errors look like one's. Given pairs of
(truth, network prediction) at the image size stage 1 writes, every combination of a grid of
oracle settings corrupts the same truths, and the settings whose row-normalised confusion is
nearest the network's win. The distance is the mean over true classes of the total-variation
distance between the two rows (each class counts alike, so thin classes matter as much as road).

Two answers: the nearest setting of the grid, and the nearest whose oracle mIoU is at a given
level (``--level``, default 0.79: a published Cityscapes DeepLabv3+ on real images), i.e. the
network's kind of errors at a real network's amount of them.
"""

from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from model.metrics import confusion_matrix, iou_per_class, row_normalised
from pipeline.numba_kernels import jit
from pipeline.stages._words import load8

N_TRAIN_IDS = 19
MIN_CLASS_PIXELS = 2000          # a true class with fewer pixels is too noisy to compare
# 432 settings around stages.yaml's (2, 0.3, 0.02, no erasure); the fit shares the work of
# settings that differ only in their last steps (bloat, edge noise): ~0.25 s a setting on the
# 104 held-out images, one core. Erase chances step finely where a real network's level lies.
DEFAULT_GRID = {"bloat_px": (0, 1, 2), "edge_noise": (0.0, 0.3, 1.0), "swap_prob": (0.0, 0.02, 0.1),
                "erase_prob": (0.0, 0.15, 0.3, 0.45, 0.6, 0.9), "erase_area_px": (0, 3000, 30000)}
LEVEL_MIOU, LEVEL_TOL = 0.79, 0.02   # a Cityscapes DeepLabv3+: ~0.78-0.80 val mIoU published
FIT_JSON, FIT_MD = "oracle_fit.json", "oracle_fit.md"


@dataclass(frozen=True)
class OracleSetting:
    """One oracle noise setting (the names of segment's ``oracle_*`` keys without the prefix)."""
    bloat_px: int
    edge_noise: float
    swap_prob: float
    erase_prob: float = 0.0
    erase_area_px: int = 0


@dataclass(frozen=True)
class Scored:
    """A setting's distance to the network's confusion and its own mIoU."""
    setting: OracleSetting
    distance: float
    miou: float


def confusion19(truth: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """19 x 19 trainId counts (rows truth, columns prediction); truth 255 and predictions
    outside the 19 trainIds are left out."""
    keep = (pred < N_TRAIN_IDS) & (truth < N_TRAIN_IDS)
    return confusion_matrix(truth[keep], pred[keep], n_classes=N_TRAIN_IDS)


def clean_confusion(truth: np.ndarray) -> np.ndarray:
    """confusion19(truth, truth): the truth's trainId pixel counts on the diagonal."""
    counts = np.bincount(truth.ravel(), minlength=256)[:N_TRAIN_IDS]
    return np.diag(counts).astype(np.int64)


def noisy_confusion(truth: np.ndarray, noisy: np.ndarray, clean: np.ndarray) -> np.ndarray:
    """confusion19(truth, noisy) from ``clean`` (clean_confusion(truth)) and the pixels that
    changed only (a few percent of the image; one numba pass, ~20x faster than counting every
    pixel again)."""
    out = clean.copy()
    _count_changes(np.ascontiguousarray(truth).ravel(), np.ascontiguousarray(noisy).ravel(), out)
    return out


@jit
def _count_changes(t, n, out) -> None:
    """out[a, a] -= 1 and out[a, b] += 1 for each pixel whose truth a became b (truth 255 left
    out; b outside the trainIds only leaves the diagonal). Equal 8-byte words are skipped."""
    k = out.shape[0]
    p = 0
    while p < t.size:
        if p + 8 <= t.size and load8(t, p) == load8(n, p):
            p += 8
            continue
        stop = min(p + 8, t.size)
        while p < stop:
            a, b = t[p], n[p]
            if a != b and a < k:
                out[a, a] -= 1
                if b < k:
                    out[a, b] += 1
            p += 1


def compared_classes(reference: np.ndarray, min_pixels: int = MIN_CLASS_PIXELS) -> np.ndarray:
    """The true classes with at least ``min_pixels`` pixels in ``reference``."""
    return np.nonzero(np.asarray(reference).sum(1) >= min_pixels)[0]


def confusion_distance(a: np.ndarray, b: np.ndarray, classes: Sequence[int]) -> float:
    """Mean over ``classes`` of the total-variation distance (half the L1) between the
    row-normalised rows of confusions ``a`` and ``b``: 0 = the same errors, 1 = disjoint."""
    ra, rb = row_normalised(a), row_normalised(b)
    idx = np.asarray(list(classes), dtype=np.int64)
    if not len(idx):
        raise ValueError("no class to compare (every class has too few pixels)")
    return float(0.5 * np.abs(ra[idx] - rb[idx]).sum(1).mean())


def miou_present(confusion: np.ndarray) -> float:
    """Mean IoU over the classes present in the truth, a class never predicted counting 0 (as
    model.segmenter_eval scores the network)."""
    c = np.asarray(confusion)
    present = c.sum(1) > 0
    return float(np.mean(np.nan_to_num(iou_per_class(c)[present]))) if present.any() else float("nan")


def corrupt(truth: np.ndarray, setting: OracleSetting, rng: np.random.Generator) -> np.ndarray:
    """The oracle's label for ``truth`` at ``setting`` (what stage 1 writes for that setting)."""
    from pipeline.stages import oracle

    return oracle.corrupt(truth, bloat_px=setting.bloat_px, edge_fraction=setting.edge_noise,
                          swap_prob=setting.swap_prob, erase_prob=setting.erase_prob,
                          erase_area_px=setting.erase_area_px, rng=rng)


def oracle_confusion(truths: Sequence[np.ndarray], setting: OracleSetting, seed: int = 0) -> np.ndarray:
    """The oracle's 19 x 19 confusion over ``truths`` at ``setting`` (image i drawn with
    seed (seed, i), so every setting sees the same random streams)."""
    total = np.zeros((N_TRAIN_IDS, N_TRAIN_IDS), np.int64)
    for i, truth in enumerate(truths):
        total += confusion19(truth, corrupt(truth, setting, np.random.default_rng([seed, i])))
    return total


def _setting_tree(settings: Sequence[OracleSetting]) -> dict:
    """{(swap, erase prob, erase area): {bloat: [(index, edge noise)]}}: the settings grouped by
    their shared first steps."""
    tree: dict = {}
    for k, s in enumerate(settings):
        head = (s.swap_prob, s.erase_prob, s.erase_area_px)
        tree.setdefault(head, {}).setdefault(s.bloat_px, []).append((k, s.edge_noise))
    return tree


def _image_confusions(truth: np.ndarray, tree: dict, streams: tuple[int, int], out: list[np.ndarray]) -> None:
    """Add each setting's confusion on one image to ``out`` (by the settings' index): swaps and
    erasure once per head of the tree, bloat once per head and bloat, edge noise per setting,
    each from the random state the steps before left (so the labels are oracle.corrupt's)."""
    from pipeline.stages import oracle

    clean = clean_confusion(truth)
    for (swap, erase, area), bloats in tree.items():
        rng = np.random.default_rng(list(streams))
        head = oracle.swap_objects(truth, swap, rng)
        head = oracle.erase_objects(head, erase, rng, area_px=area)
        state = rng.bit_generator.state
        for bloat_px, edges in bloats.items():
            grown = oracle.bloat_thin(head, bloat_px)
            for k, edge in edges:
                rng.bit_generator.state = state
                out[k] += noisy_confusion(truth, oracle.edge_noise(grown, edge, rng), clean)


def grid_confusions(truths: Sequence[np.ndarray], settings: Sequence[OracleSetting], seed: int = 0,
                    *, progress: bool = False) -> list[np.ndarray]:
    """oracle_confusion(truths, s, seed) for every s of ``settings`` (the same counts), one
    image at a time with the work that settings share done once."""
    settings = list(settings)
    out = [np.zeros((N_TRAIN_IDS, N_TRAIN_IDS), np.int64) for _ in settings]
    tree = _setting_tree(settings)
    images = enumerate(truths)
    if progress:
        from tqdm import tqdm
        images = tqdm(images, total=len(truths), desc=f"{len(settings)} oracle settings", unit="img")
    for i, truth in images:
        _image_confusions(truth, tree, (seed, i), out)
    return out


def grid_settings(grid: dict[str, Sequence] | None = None) -> list[OracleSetting]:
    """Every combination of ``grid`` (DEFAULT_GRID where None; erase keys absent: no erasure),
    an erase area only where erasure is on (erase_prob 0 is one setting whatever the area)."""
    g = DEFAULT_GRID if grid is None else grid
    seen: dict[OracleSetting, None] = {}
    for b, e, s, ep, ea in itertools.product(g["bloat_px"], g["edge_noise"], g["swap_prob"],
                                             g.get("erase_prob", (0.0,)), g.get("erase_area_px", (0,))):
        ep = float(ep)
        seen.setdefault(OracleSetting(int(b), float(e), float(s), ep, int(ea) if ep > 0 else 0))
    return list(seen)


def score(confusions: Sequence[np.ndarray], settings: Sequence[OracleSetting],
          network: np.ndarray) -> list[Scored]:
    """Each setting's distance to ``network`` and mIoU, nearest first (ties keep the order)."""
    classes = compared_classes(network)
    scored = [Scored(s, confusion_distance(c, network, classes), miou_present(c))
              for s, c in zip(settings, confusions)]
    return sorted(scored, key=lambda sd: sd.distance)


def fit_oracle(truths: Sequence[np.ndarray], network: np.ndarray, settings: Iterable[OracleSetting],
               *, seed: int = 0, progress: bool = False) -> list[Scored]:
    """Every setting scored against the network's confusion ``network``, nearest first."""
    settings = list(settings)
    return score(grid_confusions(truths, settings, seed, progress=progress), settings, network)


def level_matched(scored: Sequence[Scored], level: float = LEVEL_MIOU, tol: float = LEVEL_TOL) -> Scored | None:
    """The nearest setting whose mIoU is within ``tol`` of ``level`` (None if no setting is)."""
    return next((s for s in sorted(scored, key=lambda sd: sd.distance)
                 if abs(s.miou - level) <= tol), None)


def _row(s: Scored) -> dict:
    return dict(asdict(s.setting), distance=s.distance, miou=s.miou)


def summary(scored: list[Scored], current: Scored, network: np.ndarray, *, level: float = LEVEL_MIOU,
            tol: float = LEVEL_TOL) -> dict:
    """JSON-ready: the current setting, the nearest of the grid, the nearest at the level
    (None if no setting is there), the five nearest of each; distances and mIoUs with them."""
    at_level = [s for s in scored if abs(s.miou - level) <= tol]
    matched = level_matched(scored, level, tol)
    return {"network_miou": miou_present(network),
            "current": _row(current), "current_distance": current.distance,
            "best": _row(scored[0]), "best_distance": scored[0].distance,
            "level": {"miou": level, "tol": tol, "settings_at_level": len(at_level),
                      "best": _row(matched) if matched else None},
            "nearest": [_row(s) for s in scored[:5]], "nearest_at_level": [_row(s) for s in at_level[:5]]}


def per_class_table(confusions: dict[str, np.ndarray], names: Sequence[str],
                    classes: Sequence[int]) -> list[str]:
    """Markdown rows: per compared class, IoU and recall (row diagonal) under each confusion."""
    cols = list(confusions)
    head = "| class | " + " | ".join(f"{c} IoU / recall" for c in cols) + " |"
    rows = [head, "|---|" + "---|" * len(cols)]
    stats = {c: (iou_per_class(m), np.diag(row_normalised(m))) for c, m in confusions.items()}
    for k in classes:
        cells = [f"{stats[c][0][k]:.3f} / {stats[c][1][k]:.3f}" for c in cols]
        rows.append(f"| {names[k]} | " + " | ".join(cells) + " |")
    return rows


def _setting_line(name: str, row: dict | None) -> str:
    if row is None:
        return f"| {name} | (no setting of the grid) | | | | | | |"
    return (f"| {name} | {row['bloat_px']} | {row['edge_noise']:g} | {row['swap_prob']:g} | "
            f"{row['erase_prob']:g} | {row['erase_area_px']} | {row['miou']:.3f} | {row['distance']:.3f} |")


def report(fit: dict, confusions: dict[str, np.ndarray]) -> str:
    """The markdown of ``oracle_fit.md``: the settings and their distances, then per class."""
    from pipeline.classes import CITYSCAPES_TRAIN_IDS

    lv = fit["level"]
    lines = ["# The oracle calibrated against the segmenter (held-out images)", "",
             "distance = mean over true classes of the total-variation distance between "
             "row-normalised confusions (0 = the same errors); mIoU over the classes present", "",
             "| oracle setting | bloat_px | edge_noise | swap_prob | erase_prob | erase_area_px | "
             "oracle mIoU | distance to the network |",
             "|---|---:|---:|---:|---:|---:|---:|---:|",
             f"| the network itself | | | | | | {fit['network_miou']:.3f} | 0 |",
             _setting_line("current (stages.yaml)", fit["current"]),
             _setting_line("nearest of the grid", fit["best"]),
             _setting_line(f"nearest at mIoU {lv['miou']:g} ± {lv['tol']:g} (level-matched; "
                           f"{lv['settings_at_level']} settings there)", lv["best"]), ""]
    classes = compared_classes(confusions["network"])
    lines += per_class_table(confusions, CITYSCAPES_TRAIN_IDS, classes)
    return "\n".join(lines) + "\n"


def heldout_truths(cfg) -> list[np.ndarray]:
    """The truth of every held-out frame the segmenter's evaluation scored, as stage 1 sees it
    (undistorted; the identity on simulated drives)."""
    from model import segmenter_data as data
    from pipeline.stages import segment

    drives = data.ensure_drives(cfg, cfg.heldout_seeds, progress=False)
    return [segment._undistorted_label(segment.read_truth(f.truth), f.meta)
            for f in data.heldout_frame_list(cfg, drives)]


def current_setting(segment_params) -> OracleSetting:
    """The oracle setting of a segment ``Params`` (stages.yaml's)."""
    p = segment_params
    return OracleSetting(int(p.oracle_bloat_px), float(p.oracle_edge_noise), float(p.oracle_swap_prob),
                         float(p.oracle_erase_prob), int(p.oracle_erase_area_px))


def _arguments(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m model.oracle_fit", description=main.__doc__.split("\n")[0])
    ap.add_argument("--config", default="stages.deeplab.yaml")
    ap.add_argument("--seed", type=int, default=0, help="the oracle's random streams")
    ap.add_argument("--level", type=float, default=LEVEL_MIOU, help="mIoU of the level-matched setting")
    ap.add_argument("--level-tol", type=float, default=LEVEL_TOL, help="how far from --level it may be")
    ap.add_argument("--out-dir", default=None, help="where oracle_fit.md/json go (default segmenter.run_dir)")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """``python -m model.oracle_fit --config stages.deeplab.yaml``: after ``model.segmenter
    evaluate``, fit the oracle to the network's confusion on the same held-out images."""
    from model.segmenter import load_segmenter_config
    from model.train import save_json, write_atomically

    args = _arguments(argv)
    cfg, segment_params = load_segmenter_config(args.config)
    run_dir = Path(cfg.run_dir)
    out_dir = run_dir if args.out_dir is None else Path(args.out_dir)
    eval_json = run_dir / "segmenter_eval.json"
    if not eval_json.is_file():
        raise SystemExit(f"{eval_json}: missing; run python -m model.segmenter evaluate --config {args.config} first")
    network = np.array(json.loads(eval_json.read_text())["network"]["confusion"], np.int64)
    truths = heldout_truths(cfg)
    current = current_setting(segment_params)
    settings = grid_settings()
    extra = [current] if current not in settings else []
    confs = grid_confusions(truths, settings + extra, args.seed, progress=True)
    by_setting = dict(zip(settings + extra, confs))
    scored = score(confs[:len(settings)], settings, network)
    (now,) = score([by_setting[current]], [current], network)
    fit = summary(scored, now, network, level=args.level, tol=args.level_tol)
    tables = {"network": network, "oracle now": by_setting[current], "oracle fitted": by_setting[scored[0].setting]}
    if fit["level"]["best"] is not None:
        tables["oracle level-matched"] = by_setting[level_matched(scored, args.level, args.level_tol).setting]
    text = report(fit, tables)
    save_json(out_dir / FIT_JSON, dict(fit, images=len(truths), grid=DEFAULT_GRID, seed=args.seed))
    write_atomically(out_dir / FIT_MD, lambda p: p.write_text(text, encoding="utf-8"))
    print(text)
    print(f"written: {out_dir / FIT_MD}, {FIT_JSON}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
