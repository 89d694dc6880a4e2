"""Issue 12's measurements on a multi-drive dataset, one table:
``python -m model.learning_curve --config stages.town.yaml [--drives 1,2,4,16] [--steps N]
[--upper-bound] [--one-scan] [--out DIR] [--no-figures] [--key value ...]``.

Each variant is its own run of ``model.train`` under ``<paths.runs>/<run_name>-lc-<variant>/``:

- ``d<n>``: trained on the train-split samples of the first n drives (sorted sequence names,
  ``train.drives``; validation on their val samples), against the weak labels;
- ``truth`` (``--upper-bound``): as the largest ``d<n>`` but fitted to the visible truth
  (``train.target: truth``): how far better labels could take the same network and data;
- ``1scan`` (``--one-scan``): as the largest ``d<n>`` but fed only channel 0, the newest scan
  (``train.input_scans: 1``, the same input as ``stack.scans: 1`` on the same samples; see
  ``model.train.select_scans``): the paper's untested claim that 3 scans help.

Every variant gets the same number of updates (``--steps``, default ``train.max_steps`` or else
``train.epochs`` epochs of the largest variant's train samples; ``train.max_steps``), so a
point with little data is not also a point with little training; it is evaluated at the end of
that budget (``last.pt``) on the **whole** test split with ``model.evaluate.evaluate`` (against
the weak labels and, with truth, the visible truth; full horizon and within
``train.foreshortened_radius_m``). The table adds the trivial baselines (majority, intensity
threshold; fitted on the whole train split) and the weak labels' own score against the truth.

Writes ``learning_curve.md`` (the table), ``learning_curve.csv`` (its rows) and
``learning_curve.json`` (rows plus per-class IoU on both horizons and the Pedestrian <->
Pole-like confusion entries against labels and truth) under ``<paths.runs>/learning_curve/``
(``--out``). Resumable: a variant whose run has finished its budget with the same config and
has an ``eval.json`` of that checkpoint is neither retrained nor re-evaluated; an unfinished
one resumes from its ``last.pt``; one whose config changed (e.g. another ``--steps``) is
retrained from scratch. Other ``--key value`` arguments override ``train:`` as for model.train.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from model.config import TrainConfig, config_dict
from model.data import drive_rows
from model.train import LAST, METRICS, load_train_config, write_atomically, save_json
from pipeline.classes import PEDESTRIAN, POLE, RADAR_CLASSES
from pipeline.errors import PipelineError
from pipeline.shards.format import open_dataset, read_index

OUT_DIR = "learning_curve"
TABLE, CSV_FILE, JSON_FILE = "learning_curve.md", "learning_curve.csv", "learning_curve.json"
COLUMNS = (["variant", "drives", "train samples", "steps", "train wall s",
            "labels full", "labels near", "truth full", "truth near", "Ped->Pole", "Pole->Ped"]
           + [f"IoU {c}" for c in RADAR_CLASSES])


@dataclass(frozen=True)
class Variant:
    """One trained point of the table."""

    name: str                       # d<n> | truth | 1scan
    drives: int
    target: str = "labels"
    input_scans: int | None = None

    def what(self) -> str:
        extra = {"truth": ", fitted to the truth", "1scan": ", newest scan only"}.get(self.name, "")
        return f"first {self.drives} drive(s){extra}"


def plan_variants(n_sequences: int, drives: list[int] | None, upper_bound: bool, one_scan: bool) -> list[Variant]:
    """The variants to run: ``d<n>`` for each n (default 1, 2, 4 and every drive), then the
    truth upper bound and the 1-scan input on the largest n."""
    if drives is None:
        drives = [n for n in (1, 2, 4) if n < n_sequences] + [n_sequences]
    bad = [n for n in drives if n < 1 or n > n_sequences]
    if bad:
        raise PipelineError(f"--drives {','.join(map(str, drives))}: the dataset holds {n_sequences} "
                            f"sequence(s), so each must be 1..{n_sequences}")
    counts = sorted(set(drives))
    out = [Variant(f"d{n}", n) for n in counts]
    if upper_bound:
        out.append(Variant("truth", counts[-1], target="truth"))
    if one_scan:
        out.append(Variant("1scan", counts[-1], input_scans=1))
    return out


def variant_config(base: TrainConfig, v: Variant, steps: int) -> TrainConfig:
    return dataclasses.replace(base, run_name=f"{base.run_name}-lc-{v.name}", drives=v.drives, target=v.target,
                               input_scans=v.input_scans, max_steps=steps)


def default_steps(base: TrainConfig, train_samples: int) -> int:
    """train.max_steps, else train.epochs epochs of ``train_samples`` (the largest variant's)."""
    if base.max_steps is not None:
        return base.max_steps
    return base.epochs * math.ceil(train_samples / base.batch_size)


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def run_state(run_dir: Path, cfg: TrainConfig) -> str:
    """``done`` (trained to its budget with this config, eval.json of that checkpoint),
    ``evaluate`` (trained, not evaluated), ``resume`` (same config, unfinished), ``fresh``
    (no run, or one with another config)."""
    metrics = _read_json(run_dir / METRICS)
    if not metrics or not (run_dir / LAST).exists():
        return "fresh"
    # a field added to TrainConfig after the run was trained is absent from its record: at its
    # default it changed nothing, so the record is read with the defaults filled in
    recorded = {**json.loads(json.dumps(config_dict(TrainConfig()))), **(metrics.get("config") or {})}
    if recorded != json.loads(json.dumps(config_dict(cfg))):
        return "fresh"
    epochs = metrics.get("epochs") or []
    if not epochs or epochs[-1].get("steps_end") != cfg.max_steps:
        return "resume"
    ev = _read_json(run_dir / "eval.json")
    if ev and ev.get("checkpoint") == str(run_dir / LAST) and ev.get("epoch") == epochs[-1]["epoch"] + 1:
        return "done"
    return "evaluate"


def _num(x: Any, digits: int = 3) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _pair(section: dict | None, key: str = "miou_non_empty") -> tuple[Any, Any]:
    if not section:
        return None, None
    return section["full"].get(key), section["foreshortened"].get(key)


def confusion_entries(section: dict | None) -> dict[str, Any]:
    """Row-normalised Pedestrian -> Pole-like and Pole-like -> Pedestrian (rows = true class) on
    both horizons of one eval.json comparison."""
    if not section:
        return {}
    out = {}
    for horizon in ("full", "foreshortened"):
        norm = section[horizon]["confusion_normalised"]
        out[horizon] = {"Pedestrian->Pole-like": norm[PEDESTRIAN][POLE], "Pole-like->Pedestrian": norm[POLE][PEDESTRIAN]}
    return out


def model_row(v: Variant, cfg: TrainConfig, metrics: dict, ev: dict) -> dict[str, Any]:
    """One trained variant's row (table columns) and details (JSON only)."""
    truth = (ev.get("truth") or {}).get("model")
    lab_full, lab_near = _pair(ev)
    tr_full, tr_near = _pair(truth)
    conf = confusion_entries(truth)
    row = {"variant": v.name, "drives": v.drives, "train samples": metrics.get("train_samples"),
           "steps": cfg.max_steps, "train wall s": sum(e.get("train_time_s", 0.0) for e in metrics.get("epochs", [])),
           "labels full": lab_full, "labels near": lab_near, "truth full": tr_full, "truth near": tr_near,
           "Ped->Pole": conf.get("full", {}).get("Pedestrian->Pole-like"),
           "Pole->Ped": conf.get("full", {}).get("Pole-like->Pedestrian")}
    row.update({f"IoU {c}": (truth or {}).get("full", {}).get("iou", {}).get(c) for c in RADAR_CLASSES})
    details = {"run": cfg.run_name, "sequences": metrics.get("sequences"), "target": v.target,
               "input_channels": metrics.get("input_channels"), "checkpoint": ev.get("checkpoint"),
               "iou_vs_labels": {h: ev[h]["iou"] for h in ("full", "foreshortened")},
               "iou_vs_truth": {h: truth[h]["iou"] for h in ("full", "foreshortened")} if truth else None,
               "pedestrian_pole_vs_labels": confusion_entries(ev), "pedestrian_pole_vs_truth": conf or None}
    return {**row, "details": details}


def reference_rows(ev: dict) -> list[dict[str, Any]]:
    """Rows needing no training: the baselines against labels and truth, and the weak labels
    against the truth (from any variant's eval.json: they depend only on the dataset)."""
    truth = ev.get("truth") or {}
    rows = []
    for name in ("majority", "threshold"):
        b, bt = ev["baselines"][name], (truth.get("baselines") or {}).get(name)
        label = f"{name} ({b['class']}" + (f", tau={b['tau']})" if name == "threshold" else ")")
        lab, tr = _pair(b), _pair(bt)
        conf = confusion_entries(bt)
        rows.append({"variant": label, "labels full": lab[0], "labels near": lab[1], "truth full": tr[0], "truth near": tr[1],
                     "Ped->Pole": conf.get("full", {}).get("Pedestrian->Pole-like"),
                     "Pole->Ped": conf.get("full", {}).get("Pole-like->Pedestrian"),
                     **{f"IoU {c}": (bt or {}).get("full", {}).get("iou", {}).get(c) for c in RADAR_CLASSES}})
    for key, label in (("labels_ignore_as_empty", "weak labels (255 = Empty)"),
                       ("labels_where_labelled", "weak labels (labelled only)")):
        if key in truth:
            tr = _pair(truth[key])
            conf = confusion_entries(truth[key])
            rows.append({"variant": label, "truth full": tr[0], "truth near": tr[1],
                         "Ped->Pole": conf.get("full", {}).get("Pedestrian->Pole-like"),
                         "Pole->Ped": conf.get("full", {}).get("Pole-like->Pedestrian"),
                         **{f"IoU {c}": truth[key]["full"]["iou"].get(c) for c in RADAR_CLASSES}})
    return rows


def _cell(row: dict, col: str) -> str:
    value = row.get(col)
    if value is None:
        return "-"
    if col == "train wall s":
        return f"{value:.1f}"
    return _num(value) if isinstance(value, float) else str(value)


def markdown(rows: list[dict], head: list[str]) -> str:
    lines = head + ["", "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(_cell(r, c) for c in COLUMNS) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow(["" if r.get(c) is None else r[c] for c in COLUMNS])
    return buf.getvalue()


def learning_curve(base: TrainConfig, dataset_dir: str | Path, runs_dir: str | Path, *, drives: list[int] | None = None,
                   steps: int | None = None, upper_bound: bool = False, one_scan: bool = False,
                   out_dir: str | Path | None = None, progress: bool = True, figures: bool = True) -> list[dict]:
    """Train and evaluate every variant (skipping finished ones), write the table; returns its rows."""
    from model.evaluate import evaluate
    from model.train import train

    dataset_dir, runs_dir = Path(dataset_dir), Path(runs_dir)
    out_dir = Path(out_dir) if out_dir else runs_dir / OUT_DIR
    manifest = open_dataset(dataset_dir)
    if upper_bound and not manifest.has_truth:
        raise PipelineError(f"{dataset_dir}: --upper-bound trains on the truth, but this dataset has none "
                            f"(manifest has_truth is not true)")
    n_seq = len(set(_all_sequences(dataset_dir)))   # index.parquet, checked against the manifest
    variants = plan_variants(n_seq, drives, upper_bound, one_scan)
    biggest = drive_rows(dataset_dir, max(v.drives for v in variants))
    steps = steps if steps is not None else default_steps(base, biggest.samples("train"))
    print(f"learning curve on {dataset_dir} ({n_seq} sequence(s)): {len(variants)} variant(s), {steps} steps each")

    rows: list[dict] = []
    tau: int | None = None
    last_eval: dict | None = None
    for i, v in enumerate(variants, 1):
        cfg = variant_config(base, v, steps)
        run_dir = runs_dir / cfg.run_name
        state = run_state(run_dir, cfg)
        print(f"[{i}/{len(variants)}] {v.name}: {v.what()} -> {run_dir}", flush=True)
        t0 = time.perf_counter()
        if state == "done":
            print(f"  already trained ({steps} steps) and evaluated: not retrained (delete {run_dir} to redo it)")
        else:
            if state in ("fresh", "resume"):
                if state == "fresh" and (run_dir / LAST).exists():
                    print(f"  {run_dir} was trained with another config: retraining from scratch")
                train(cfg, dataset_dir, run_dir, fresh=state == "fresh", progress=progress)
            else:
                print(f"  already trained ({steps} steps): evaluating only")
            evaluate(cfg, dataset_dir, run_dir, checkpoint=run_dir / LAST, progress=progress, tau=tau, figures=figures)
        metrics = _read_json(run_dir / METRICS) or {}
        ev = _read_json(run_dir / "eval.json") or {}
        tau = ev.get("baselines", {}).get("threshold", {}).get("tau", tau)
        last_eval = ev
        row = model_row(v, cfg, metrics, ev)
        rows.append(row)
        print(f"  {v.name}: non-Empty mIoU vs labels {_num(row['labels full'])} / {_num(row['labels near'])}, "
              f"vs truth {_num(row['truth full'])} / {_num(row['truth near'])} ({time.perf_counter() - t0:.0f} s)",
              flush=True)
    assert last_eval is not None
    rows += reference_rows(last_eval)
    radius = base.foreshortened_radius_m
    head = [f"# Learning curve: {dataset_dir.name}", "",
            f"Test split: {last_eval.get('samples')} samples (the whole dataset's, the same for every row). "
            f"mIoU over the 6 non-Empty classes, full horizon and near (within {radius:g} m), against the weak labels "
            f"and against the visible truth (hidden pixels never scored). Every model: {steps} updates, "
            f"evaluated at last.pt; width {base.width}, batch {base.batch_size}, lr {base.lr}, seed {base.seed}. "
            f"Ped->Pole / Pole->Ped: row-normalised confusion against the truth (full horizon; rows = true class). "
            f"IoU columns: against the truth, full horizon. Baselines are fitted on the whole train split."]
    out_dir.mkdir(parents=True, exist_ok=True)
    table = [{k: v for k, v in r.items() if k != "details"} for r in rows]
    write_atomically(out_dir / TABLE, lambda p: p.write_text(markdown(table, head), encoding="utf-8"))
    write_atomically(out_dir / CSV_FILE, lambda p: p.write_text(csv_text(table), encoding="utf-8"))
    save_json(out_dir / JSON_FILE, {"dataset": str(dataset_dir), "fingerprint": manifest.fingerprint,
                                    "steps": steps, "radius_m": radius, "columns": COLUMNS, "rows": rows})
    print(markdown(table, []).strip())
    print(f"wrote {out_dir / TABLE}, {CSV_FILE} and {JSON_FILE}")
    return rows


def _all_sequences(dataset_dir: Path) -> list[str]:
    return read_index(dataset_dir).column("sequence").to_pylist()


def _int_list(text: str) -> list[int]:
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.learning_curve", description=__doc__.split("\n")[0],
                                     epilog="Any other train.* key overrides as --key value.", allow_abbrev=False)
    parser.add_argument("--config", default="stages.yaml", help="stages.yaml (default: %(default)s)")
    parser.add_argument("--drives", type=_int_list, default=None,
                        help="drive counts, e.g. 1,2,4,16 (default: 1,2,4 and all)")
    parser.add_argument("--steps", type=int, default=None,
                        help="updates per variant (default: train.max_steps, else train.epochs epochs of the "
                             "largest variant)")
    parser.add_argument("--upper-bound", action="store_true", help="also train on the truth (train.target: truth)")
    parser.add_argument("--one-scan", action="store_true", help="also train on the newest scan only (input_scans: 1)")
    parser.add_argument("--out", default=None, help="output folder (default: <paths.runs>/learning_curve)")
    parser.add_argument("--no-figures", action="store_true", help="no evaluation figures (eval.json only)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args, overrides = parser.parse_known_args(argv)
    if args.steps is not None and args.steps < 1:
        parser.error("--steps must be >= 1")
    base, dataset_dir, runs_dir = load_train_config(args.config, overrides)
    learning_curve(base, dataset_dir, runs_dir, drives=args.drives, steps=args.steps, upper_bound=args.upper_bound,
                   one_scan=args.one_scan, out_dir=args.out, progress=not args.no_progress,
                   figures=not args.no_figures)
    return 0


if __name__ == "__main__":
    from pipeline.errors import run_verb
    sys.exit(run_verb(main, sys.argv[1:]))
