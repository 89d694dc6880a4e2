"""Toy stages for the engine tests: small, fast, deterministic modules that follow
pipeline/stage_api.py (source -> window -> sample), plus a fake shard writer, so the
engine's machinery is proven without the real stages."""
