"""Batch evaluation of the localiser on test routes (paper section "Experiments").

Rooms, in the order a run passes them: ``inputs`` (test routes, estimates, settings),
``paper`` (the paper's methods over the routes) and ``extended`` (the methods beyond the
paper on the same routes), ``results`` (result types), ``metrics`` (numbers and tables of
rows), ``report`` and ``figures`` (markdown and PNGs), ``run`` (a whole evaluation of a
warehouse version, written to ``eval/<run>/``). This face re-exports their public names."""

from __future__ import annotations

from bsdpipe.core.credit import OSM_CREDIT  # noqa: F401
from bsdpipe.evaluate.extended import (  # noqa: F401
    MAP_CACHE,
    THRESHOLDS,
    ExtendedRunner,
    choose_threshold,
    compare,
    map_inputs,
    method_run,
    paper_run,
    render_compare,
    routes_run_metrics,
    with_threshold,
)
from bsdpipe.evaluate.inputs import (  # noqa: F401
    Setting,
    TestRoutes,
    check_q,
    draw_test_routes,
    estimate_probs,
    estimates_for_routes,
    estimates_from_frame,
    estimates_path,
    flip_uniforms,
    load_estimates,
    read_test_routes,
    route_turns,
    simulate_estimates,
    simulated_settings,
    validate_test_routes,
)
from bsdpipe.evaluate.metrics import (  # noqa: F401
    BOUNDS,
    asdict_cfg,
    first_and_correct,
    localisation_frame,
    localisation_pcts,
    masked,
    pct,
    results_frame,
    routes_metrics,
    run_metrics,
    summarise_result,
)
from bsdpipe.evaluate.paper import (  # noqa: F401
    run_method,
)
from bsdpipe.evaluate.report import (  # noqa: F401
    ceiling_table,
    criteria_table,
    report_markdown,
    sweep_table,
    top1_table,
    within_table,
)
from bsdpipe.evaluate.results import (  # noqa: F401
    STEP_FIELDS,
    EvalInputs,
    EvalResult,
    MethodRun,
)
from bsdpipe.evaluate.run import (  # noqa: F401
    COMPARE_CRITERIA,
    default_run_name,
    evaluate_city,
    evaluate_routes,
    prepare,
    run_inputs,
    write_run,
)
