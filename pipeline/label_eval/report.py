"""evaluate-labels' output: the tables it prints (label scores, the strong-return audit, the
stacked samples, ablations) and its figure."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from pipeline.classes import RADAR_CLASSES

# the range-band tables' columns: (title, key, width, is a ratio)
LABEL_BAND_COLUMNS = (("coverage", "coverage", 10, True), ("accuracy", "accuracy_labelled", 10, True),
                      ("labelled", "labelled_cells", 12, False), ("obj. cells", "object_labelled_cells", 12, False),
                      ("Empty prec", "empty_precision", 12, True), ("Empty rec", "empty_recall", 11, True))
AUDIT_BAND_COLUMNS = (("obj->Empty", "object_as_empty", 11, True), ("Empty prec", "empty_precision", 11, True),
                      ("strong obj cells", "strong_object_cells", 18, False))


def _ratio(v: float | None) -> str:
    """A ratio to three decimals; ``   -`` where there is none."""
    return "   -" if v is None else f"{v:.3f}"


def band_table(bands: Mapping[str, Mapping[str, Any]], columns: tuple[tuple[str, str, int, bool], ...]) -> list[str]:
    """A header and one row per range band; ``columns``: (title, key, width, is a ratio) each,
    ratios to three decimals, counts as they are."""
    rows = [f"{'range band':<14}" + "".join(f"{title:>{width}}" for title, _, width, _ in columns)]
    for band, m in bands.items():
        rows.append(f"{band:<14}" + "".join(f"{_ratio(m[key]) if ratio else m[key]:>{width}}"
                                            for _, key, width, ratio in columns))
    return rows


def format_label_table(summary: Mapping[str, Any]) -> str:
    rows = [f"{'class':<14}{'prec':>8}{'recall':>8}{'IoU':>8}  |{'prec~':>8}{'recall~':>9}{'F1~':>8}"
            f"{'true cells':>12}{'boundary':>10}"]
    f = _ratio
    for name, m in summary["classes"].items():
        rows.append(f"{name:<14}{f(m['precision']):>8}{f(m['recall']):>8}{f(m['iou']):>8}  |"
                    f"{f(m['precision_tol']):>8}{f(m['recall_tol']):>9}{f(m['f1_tol']):>8}"
                    f"{m['true_cells']:>12}{m['true_boundary_cells']:>10}")
    rows.append(f"strict mIoU {f(summary['miou'])}   tolerant mF1 (objects) {f(summary['mf1_tol'])}   "
                f"coverage {f(summary['coverage'])}   accuracy (labelled cells) "
                f"{f(summary['accuracy_labelled'])}   scans {summary['scans']}")
    rows.append("(~ = within ±1 azimuth, ±3 bins; recall~ over object boundary cells)")
    rows.append(f"Empty: precision {f(summary['empty_precision'])}, recall {f(summary['empty_recall'])} "
                "(cells labelled Empty that are / truly Empty cells that are labelled so)")
    rows += band_table(summary["bands"], LABEL_BAND_COLUMNS)
    return "\n".join(rows)


def format_audit(audit: Mapping[str, Any] | None) -> str:
    """The strong-return audit table (``audit``)."""
    if not audit:
        return "(no strong-return audit: no radar scans beside the truth)"
    rows = [f"strong returns (power > {audit['strong_power']}): objects labelled Empty "
            f"{_ratio(audit['object_as_empty'])}, Empty precision {_ratio(audit['empty_precision'])}, "
            f"labelled Empty {_ratio(audit['strong_labelled_empty'])}"]
    rows += band_table(audit["bands"], AUDIT_BAND_COLUMNS)
    return "\n".join(rows)


def format_cartesian(cart: Mapping[str, Any] | None) -> str:
    if not cart:
        return "(no stacked samples with a visible truth: Cartesian scores skipped)"
    f = _ratio
    head = f"{'stacked labels vs truth':<26}{'mIoU':>7}{'mIoU*':>7}" + "".join(f"{n[:6]:>8}" for n in RADAR_CLASSES)
    rows = [f"Cartesian, {cart['samples']} samples, labelled pixels {f(cart['labelled_fraction'])}, "
            f"object pixels kept {f(cart.get('object_pixels_kept'))} (of the pixels holding an "
            "object-labelled polar cell; * = the 6 non-Empty classes)", head]
    for key, name in (("ignore_as_empty", "ignore counted as Empty"), ("where_labelled", "only where labelled")):
        m = cart[key]
        rows.append(f"{name:<26}{f(m['miou']):>7}{f(m['miou_non_empty']):>7}" + "".join(f"{f(v):>8}" for v in m["iou"]))
    return "\n".join(rows)


def format_report(doc: Mapping[str, Any]) -> str:
    """Everything ``score_all`` measured, as text: visible truth first (what the radar can see),
    then the visible truth over the beam's width, the occupancy truth, the stacked samples."""
    parts = []
    if doc.get("visible"):
        parts += ["== weak labels vs VISIBLE truth (what the radar can see) ==", format_label_table(doc["visible"]),
                  format_audit(doc["visible"]["audit"])]
    else:
        parts.append("(no visible truth under <drive>/sim/radar_visible: simulate the drive again to get it)")
    if doc.get("visible_beam"):
        parts += ["", "== weak labels vs VISIBLE truth over the beam (all 5 sub-rays of the 1.8 deg beam) ==",
                  format_label_table(doc["visible_beam"]), format_audit(doc["visible_beam"]["audit"])]
    else:
        parts.append("(no visible truth over the beam under <drive>/sim/radar_visible_beam: simulate the "
                     "drive again to get it)")
    parts += ["", "== weak labels vs OCCUPANCY truth (object footprints, interiors included) ==",
              format_label_table(doc["occupancy"]), "", format_cartesian(doc.get("cartesian"))]
    return "\n".join(parts)


def format_ablations(results: Mapping[str, Mapping[str, Any]]) -> str:
    """One row per variant: tolerant precision per object class and mF1 against the visible
    truth (occupancy where there is none), the audit, and the stacked samples' mIoU."""
    names = list(RADAR_CLASSES[1:])
    head = (f"{'variant':<30}{'mF1~':>7}" + "".join(f"{n[:6]:>8}" for n in names)
            + f"{'kept':>7}{'cover':>7}{'Eprec':>7}{'o->E':>7}{'sEprec':>7}{'obj40-80':>10}{'cart*':>7}{'cartL*':>7}")
    rows = [head, "-" * len(head)]
    f = lambda v: "  -" if v is None else f"{v:.3f}"  # noqa: E731
    for variant, doc in results.items():
        s = doc["visible"] or doc["occupancy"]
        au = s.get("audit") or {}
        cart = doc.get("cartesian") or {}
        cm = lambda k: (cart.get(k) or {}).get("miou_non_empty")  # noqa: E731
        rows.append(f"{variant:<30}{f(s['mf1_tol']):>7}"
                    + "".join(f"{f(s['classes'][n]['precision_tol']):>8}" for n in names)
                    + f"{f(cart.get('object_pixels_kept')):>7}"
            + f"{f(s['coverage']):>7}{f(s['empty_precision']):>7}{f(au.get('object_as_empty')):>7}"
                    + f"{f(au.get('empty_precision')):>7}{s['bands']['40-80m']['object_labelled_cells']:>10}"
                    + f"{f(cm('ignore_as_empty')):>7}{f(cm('where_labelled')):>7}")
    rows.append("per class: tolerant precision; kept: object pixels kept by the Cartesian sampling; cover: object boundary cells with a label; Eprec: Empty "
                "precision (all cells); o->E: strong object returns labelled Empty; sEprec: Empty precision "
                "on strong returns; obj40-80: object-labelled cells 40-80 m; cart*/cartL*: stacked labels' "
                "non-Empty mIoU vs truth (ignore as Empty / where labelled)")
    return "\n".join(rows)


def plot_summary(summary: Mapping[str, Any], path: Path, ablations: Mapping[str, Any] | None = None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = 3 if ablations else 2
    fig, axes = plt.subplots(1, n, figsize=(6 * n, 4.2))
    names = list(summary["classes"])
    x = np.arange(len(names))
    for i, metric in enumerate(("precision_tol", "recall_tol", "iou")):
        vals = [summary["classes"][c][metric] or 0 for c in names]
        axes[0].bar(x + (i - 1) * 0.27, vals, 0.27, label=metric.replace("iou", "IoU (strict)"))
    axes[0].set_xticks(x, names, rotation=30, ha="right")
    axes[0].set_ylim(0, 1)
    axes[0].set_title("weak labels vs simulator truth")
    axes[0].legend()
    bands = list(summary["bands"])
    xb = np.arange(len(bands))
    axes[1].bar(xb - 0.2, [summary["bands"][b]["coverage"] or 0 for b in bands], 0.4, label="coverage")
    axes[1].bar(xb + 0.2, [summary["bands"][b]["accuracy_labelled"] or 0 for b in bands], 0.4,
                label="accuracy (labelled)")
    axes[1].set_xticks(xb, bands)
    axes[1].set_ylim(0, 1)
    axes[1].set_title("by range band")
    axes[1].legend()
    if ablations:
        v = list(ablations)
        axes[2].barh(np.arange(len(v)), [ablations[k]["mf1_tol"] or 0 for k in v])
        axes[2].set_yticks(np.arange(len(v)), v)
        axes[2].invert_yaxis()
        axes[2].set_title("ablations: tolerant mF1 (object classes)")
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
