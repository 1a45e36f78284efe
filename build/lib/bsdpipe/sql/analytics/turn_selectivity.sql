-- Turn-pattern selectivity per length: rows per distinct turn pattern (min/median/mean/max) and the expected candidates left by an exact turn filter
-- param length: integer = null -- only this route length (null: all lengths)
--
-- expected_candidates = sum(c^2) / sum(c) over the patterns' row counts c: the number of routes
-- sharing the turn pattern of a route drawn uniformly from the database (what the exact turn
-- filter leaves to rank by Hamming distance); filter_share = expected_candidates / routes.
with per_pattern as (
    select length, tp, count(*) as c
    from routes
    where $length is null or length = $length
    group by length, tp
)

select
    length,
    count(*) as patterns,
    sum(c)::BIGINT as routes,
    min(c) as min_rows,
    median(c) as median_rows,
    round(avg(c), 2) as mean_rows,
    max(c) as max_rows,
    round(sum(c * c) / sum(c), 2) as expected_candidates,
    round(sum(c * c) / sum(c) / sum(c), 6) as filter_share
from per_pattern
group by length
order by length
