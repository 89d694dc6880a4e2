"""``python -m pipeline evaluate-labels``: print the label scores of a config's work dir
(and, ``--ablations``, of each design choice switched off), write label_eval.json/.png."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from pipeline.config import load_config
from pipeline.label_eval import evaluate
from pipeline.label_eval.ablations import run_ablations
from pipeline.label_eval.report import format_ablations, format_report, plot_summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline evaluate-labels", description=evaluate.__doc__.split("\n")[0])
    ap.add_argument("--config", default="stages.yaml")
    ap.add_argument("--out", default=None, help="where label_eval.json/.png go (default <runs>/label-eval)")
    ap.add_argument("--ablations", action="store_true",
                    help="also run the stages with each design choice switched off and compare")
    ap.add_argument("--workers", type=int, default=None, help="engine worker processes for the ablations")
    args = ap.parse_args(argv)

    config = load_config(args.config)
    out = Path(args.out) if args.out else Path(config.paths.runs) / "label-eval"
    out.mkdir(parents=True, exist_ok=True)
    doc: dict[str, Any] = evaluate.score_all(Path(config.work_dir), [Path(s) for s in config.sequences])
    print(format_report(doc))
    abl = None
    if args.ablations:
        abl = run_ablations(config, out, workers=args.workers, progress=sys.stderr.isatty())
        print()
        print(format_ablations(abl))
        doc["ablations"] = abl
    (out / "label_eval.json").write_text(json.dumps(doc, indent=2))
    main_table = doc["visible"] or doc["occupancy"]
    plot_summary(main_table, out / "label_eval.png",
                 {k: v["visible"] or v["occupancy"] for k, v in abl.items()} if abl else None)
    print(f"\nwrote {out / 'label_eval.json'} and {out / 'label_eval.png'}")
    return 0
