"""``python -m pipeline <verb> [args]``: one entry point; each verb lives in its own module and
is imported only when used (so ``status`` never imports torch)."""

from __future__ import annotations

import importlib
import sys

from pipeline.errors import run_verb

VERBS: dict[str, tuple[str, str, str]] = {
    # verb: (module, function, one-line help)
    "simulate": ("pipeline.engine.cli", "simulate_main", "write a synthetic drive in the RobotCar layout"),
    "run": ("pipeline.engine.cli", "run_main", "run the stages of stages.yaml and write shards"),
    "status": ("pipeline.engine.cli", "status_main", "per stage: items done, stale, failed, missing"),
    "dag": ("pipeline.engine.cli", "dag_main", "print the stage graph (mermaid)"),
    "verify": ("pipeline.shards", "verify_main", "re-check a dataset's checksums, schema and counts"),
    "push": ("pipeline.sharing_cli", "push_main", "copy a dataset to the shared location"),
    "pull": ("pipeline.sharing_cli", "pull_main", "copy a dataset from the shared location"),
    "datasets": ("pipeline.sharing_cli", "datasets_main", "list local (or --remote) datasets"),
    "evaluate-labels": ("pipeline.label_eval.cli", "main",
                        "score the accumulated labels against the simulator's truth"),
}


def usage() -> str:
    lines = ["usage: python -m pipeline <verb> [args]   (python -m pipeline <verb> --help)", "", "verbs:"]
    lines += [f"  {verb:<16} {help_}" for verb, (_, _, help_) in VERBS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    verb, rest = argv[0], argv[1:]
    if verb not in VERBS:
        print(f"unknown verb {verb!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module, func, _ = VERBS[verb]
    return run_verb(lambda argv: getattr(importlib.import_module(module), func)(argv), rest)


if __name__ == "__main__":
    sys.exit(main())
