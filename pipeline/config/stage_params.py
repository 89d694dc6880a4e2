"""The ``stages`` section: each stage's module imported and its mapping checked against the
module's ``Params`` dataclass (and its optional ``validate(params)``), in run order."""

from __future__ import annotations

import dataclasses
import importlib
import types
from dataclasses import dataclass
from typing import Any

from pipeline.config.checker import Checker, field_error, to_plain
from pipeline.config.located import Located, got

STAGE_MODULE_KEY = "module"          # reserved key in a stage's mapping: the module to import
REQUIRED_STAGE_ATTRS = ("OUTPUT_EXT", "UPSTREAM", "Params", "plan", "run")


@dataclass
class CheckedStages:
    """The ``stages`` section checked: per stage (in run order) its Params, module name and
    resolved plain mapping (what the config's ``raw`` holds)."""

    params: dict[str, Any]
    modules: dict[str, str]
    raw: dict[str, Any]


def check_stages(chk: Checker, loc: Located, stages_doc: Any) -> CheckedStages:
    """Every stage's mapping against its module's Params; a stage's UPSTREAM must come first."""
    if not isinstance(stages_doc, dict) or not stages_doc:
        raise loc.error(("stages",), "expected a mapping of stage name -> params (at least one stage)")
    out = CheckedStages(params={}, modules={}, raw={})
    for name, body in stages_doc.items():
        spath = ("stages", name)
        body = {} if body is None else body
        if not isinstance(body, dict):
            raise loc.error(spath, f"expected a mapping of params, got {got(body)}")
        mod_name = body.get(STAGE_MODULE_KEY, f"pipeline.stages.{name}")
        if not isinstance(mod_name, str):
            raise loc.error(spath + (STAGE_MODULE_KEY,), f"expected a module name, got {got(mod_name)}")
        module = import_stage(loc, spath, mod_name, name)
        for up in module.UPSTREAM:
            if up not in out.params:
                where = "is not in stages" if up not in stages_doc else "must come before it"
                raise loc.error(spath, f"upstream stage {up!r} (UPSTREAM of {mod_name}) {where}", key_line=True)
        p = chk.dataclass(body, module.Params, spath, ignore=(STAGE_MODULE_KEY,))
        validate = getattr(module, "validate", None)
        if callable(validate):
            try:
                validate(p)
            except ValueError as err:
                raise field_error(loc, spath, str(err), module.Params) from None
        out.params[name] = p
        out.modules[name] = mod_name
        out.raw[name] = ({STAGE_MODULE_KEY: mod_name} if STAGE_MODULE_KEY in body else {}) | to_plain(p)
    return out


def import_stage(loc: Located, spath: tuple, mod_name: str, name: str) -> types.ModuleType:
    """The stage module ``mod_name``; not found, broken or not a stage module is an error at
    the stage's key."""
    try:
        module = importlib.import_module(mod_name)
    except ModuleNotFoundError as err:
        if err.name and mod_name.startswith(err.name):
            raise loc.error(spath, f"stage module {mod_name!r} not found (set `module:` or add "
                                   f"pipeline/stages/{name}.py)", key_line=True) from None
        raise loc.error(spath, f"cannot import stage module {mod_name!r}: {err}", key_line=True) from None
    except Exception as err:  # a broken stage module: say which and why
        raise loc.error(spath, f"cannot import stage module {mod_name!r}: {type(err).__name__}: {err}",
                        key_line=True) from None
    missing = [a for a in REQUIRED_STAGE_ATTRS if not hasattr(module, a)]
    if missing or not dataclasses.is_dataclass(getattr(module, "Params", None)):
        raise loc.error(spath, f"{mod_name} is not a stage module (missing {', '.join(missing) or 'a Params dataclass'}; "
                               "see pipeline/stage_api.py)", key_line=True)
    return module
