"""``python -m pipeline.config [stages.yaml]``: check a config and name its stages."""

import sys

from pipeline.config import load_config

cfg = load_config(sys.argv[1] if len(sys.argv) > 1 else "stages.yaml", check_paths=False)
print(f"{cfg.path}: ok ({', '.join(cfg.stage_names)})")
