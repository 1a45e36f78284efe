"""Localisation by route matching: bootstrapping, the consistency criterion, tracking.

The paper (section "Localisation and bootstrapping"): at step n the query is the last n
estimated BSDs and the n-1 observed turns; the best route r*_n is the route of length n with
the lowest Hamming distance among those with the identical turn pattern (``bsd+turns``), among
all routes (``bsd``), or, for ``turns``, any route with the turn pattern (all tie at distance 0).
The query grows (bootstrapping) until the consistency criterion holds; after that the query
length is fixed at the length it had then and the window slides one step at a time (tracking).
Before localisation the query grows to at most the warehouse's longest route M and then slides
at M.

Consistency (``Criterion``). Step k is *consistent* when its best route shares at least
``share`` of the previous step's best route's locations::

    share_k = |locs(r*_k) & locs(r*_(k-1))| / |locs(r*_(k-1))|

and the sequence is localised at the first step n at which ``steps`` successive steps
(n-steps+1 .. n) are consistent; with the paper's 5 steps the earliest is n = 6 (routes
r*_1 .. r*_6, five comparisons).

Ties. Search returns candidates in the total order (hamming, start, path), so among routes tied
at the best distance the one with the lowest (start, path) is "best"; that fixed order lets one
family of tied routes keep winning as the query grows and fakes consistency. Criteria:

- ``paper``: the rule above, ties resolved by the fixed order (the paper does not say more).
- ``untied``: a step counts as consistent only if no route ending at a *different location*
  is at the best distance (a tie with a route that ends where the best one ends does not change
  the estimate and is allowed).
- ``margin:N``: a step counts only if every route ending at a different location is at least N
  bits further from the query than the best one (``untied`` == ``margin:1``); N bits are a
  likelihood ratio of (q / (1 - q))^N (3^N at q = 0.75).
- ``confident:N``: ``untied`` at every step of the streak, and at the step where it is
  declared the best route beats every route ending elsewhere by at least N bits (N = 3 was
  chosen on London test routes drawn with seeds 1 and 2, never on the reported seed 0).

The margin is measured within the top-k candidates; when all k end where the best one ends
the margin is bounded below by (k-th distance - best distance), so it is never overstated.

Confidence (section "Probabilistic formulation"): the likelihood ratio of the best route over
the second best, P(r1|s)/P(r2|s) = ((1 - q) / q)^(H1 - H2) = (q / (1 - q))^(H2 - H1); with
separate junction / gap accuracies the exponent is split by bit type. Returned as log10.

Rooms: ``criterion`` (the one consistency rule), ``candidates`` (search output and per-step
summaries), ``localiser`` (the paper's online localiser), ``single`` (one sequence through a
method beyond the paper); ``beyond/`` holds the models beyond the paper (observation model,
likelihood search, forward filters, off-location captures, their runner). This face
re-exports the public names.
"""

from __future__ import annotations

from bsdpipe.localise.candidates import (  # noqa: F401
    GAP_BITS,
    JUNCTION_BITS,
    Candidates,
    SearchFn,
    StepBatch,
    method_query,
    qlogit,
    summarise,
)
from bsdpipe.localise.criterion import (  # noqa: F401
    CRITERION_SPEC,
    NO_COMPETITOR,
    Criterion,
    criteria_from_config,
    location_share,
)
from bsdpipe.localise.localiser import (  # noqa: F401
    Localiser,
    StepResult,
    version_search,
)
from bsdpipe.localise.single import (  # noqa: F401
    EXTENDED_NEEDS,
    float_list,
    localise_extended,
)
