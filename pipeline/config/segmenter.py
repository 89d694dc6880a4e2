"""The ``segmenter`` section (stage 1's DeepLab, trained by ``python -m model.segmenter``),
checked against ``model.config.SegmenterConfig`` (fields, defaults, ``validate``) by the one
checker, like ``train``; plus the rules across sections: the segmenter's drives are never the
dataset's own, and a segment stage that runs the model this section exports feeds it images of
the size it was trained on.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pipeline.config.checker import Checker, field_error
from pipeline.config.located import Located, got
from pipeline.config.train import model_config_class

if TYPE_CHECKING:
    from model.config import SegmenterConfig

SEGMENTER = ("segmenter",)


def check_segmenter(chk: Checker, loc: Located, body: Any, *, dataset: Any = None,
                    segment: Any = None) -> "SegmenterConfig":
    """``segmenter`` (absent = every default) as a validated SegmenterConfig. ``dataset`` (the
    checked DatasetSection) and ``segment`` (the segment stage's Params), when given, are
    checked against it."""
    if body is None:
        body = {}
    if not isinstance(body, dict):
        raise loc.error(SEGMENTER, f"expected a mapping, got {got(body)}")
    cfg = chk.dataclass(body, model_config_class(loc, SEGMENTER, "SegmenterConfig"), SEGMENTER)
    validated(cfg, loc)
    from pipeline.robotcar import CAMERAS
    for i, cam in enumerate(cfg.cameras):
        if cam not in CAMERAS:
            raise loc.error(SEGMENTER + ("cameras", i), f"unknown camera {cam!r} (one of {', '.join(CAMERAS)})")
    sim = getattr(dataset, "simulate", None)
    if sim is not None:
        for key in ("train_seeds", "heldout_seeds"):
            shared = sorted(set(getattr(cfg, key)) & set(sim.seeds))
            if shared:
                raise loc.error(SEGMENTER + (key,), f"seeds {shared} are also the dataset's (dataset.simulate."
                                                    "seeds): the segmenter must never see the drives it labels")
    if segment is not None and segment.checkpoint is not None and segment.checkpoint == cfg.out \
            and segment.input_size is not None and tuple(segment.input_size) != tuple(cfg.input_size):
        raise loc.error(("stages", "segment", "input_size"),
                        f"{list(segment.input_size)}, but the model at {cfg.out} (segmenter.out) is trained "
                        f"at segmenter.input_size {list(cfg.input_size)}: set both to the same size")
    return cfg


def validated(cfg: "SegmenterConfig", loc: Any) -> "SegmenterConfig":
    """``cfg.validate()`` with its message placed at the key it names."""
    try:
        cfg.validate()
    except ValueError as err:
        raise field_error(loc, SEGMENTER, str(err), type(cfg)) from None
    return cfg
