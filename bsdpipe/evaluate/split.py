"""An evaluation split into independent parts, one per method, and merged back.

``split_methods(inputs)`` gives one ``EvalInputs`` per method (same routes, settings, seed and
criteria); ``bsdpipe.evaluate.run_inputs`` runs each part on its own (a task per method in an
orchestrator, possibly on different workers); ``merge_results(inputs, parts)`` puts the runs
back in the order a single ``run_inputs(inputs)`` produces (settings outer, methods inner), so
``write_run`` writes the same tables and report.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from bsdpipe.core.errors import InputError
from bsdpipe.evaluate.results import EvalInputs, EvalResult


def split_methods(inputs: EvalInputs) -> list[EvalInputs]:
    return [dataclasses.replace(inputs, cfg=dataclasses.replace(inputs.cfg, methods=(m,)))
            for m in inputs.cfg.methods]


def merge_results(inputs: EvalInputs, parts: Sequence[EvalResult]) -> EvalResult:
    methods = list(inputs.cfg.methods)
    labels = [s.label for s in inputs.settings]
    runs = [r for p in parts for r in p.runs]
    got = sorted({r.method for r in runs})
    if got != sorted(methods):
        raise InputError(f"merge_results: parts hold methods {got}, the evaluation has "
                         f"{sorted(methods)}.")
    runs.sort(key=lambda r: (labels.index(r.setting.label), methods.index(r.method)))
    info: dict = {}
    for p in parts:
        for k, v in p.info.items():
            info.setdefault(k, v)
    return EvalResult(parts[0].routes, parts[0].criteria, runs,
                      sum(p.seconds for p in parts), info)
