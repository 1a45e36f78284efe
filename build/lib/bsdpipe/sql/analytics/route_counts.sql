-- Route counts per length and per turn-pattern bucket (partition), with a total row per length
-- param length: integer = null -- only this route length (null: all lengths)
--
-- Rows with bucket = null are the per-length totals. `patterns` = distinct turn patterns,
-- `share` = the bucket's share of its length's routes.
with routes_sel as (
    select length, bucket, tp
    from routes
    where $length is null or length = $length
),

counted as (
    select
        length,
        bucket,
        count(*) as routes,
        count(distinct tp) as patterns
    from routes_sel
    group by grouping sets ((length, bucket), (length))
)

select
    length,
    bucket,
    routes,
    patterns,
    round(routes / sum(routes) filter (where bucket is null) over (partition by length), 4) as share
from counted
order by length, bucket nulls last
