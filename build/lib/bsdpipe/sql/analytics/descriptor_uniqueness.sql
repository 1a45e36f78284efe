-- Descriptor uniqueness per length: share of routes whose descriptor (or descriptor + turn pattern) is unique, and the mean P(r|s) (the paper's P(r|s) with exact descriptors)
-- param min_length: integer = 1 -- shortest route length included
-- param max_length: integer = null -- longest route length included (null: all)
--
-- With the ground-truth descriptor s of a route r and a uniform prior over routes,
-- P(r|s) = 1 / #routes with descriptor s; its mean over the routes of a length is
-- distinct descriptors / routes. `_tp` columns use descriptor + turn pattern as the key.
with sel as (
    select length, tp, d0, d1, d2
    from routes
    where length >= $min_length and ($max_length is null or length <= $max_length)
),

by_desc as (
    select length, count(*) as c
    from sel
    group by length, d0, d1, d2
),

by_desc_tp as (
    select length, count(*) as c
    from sel
    group by length, d0, d1, d2, tp
),

desc_stats as (
    select
        length,
        sum(c)::BIGINT as routes,
        count(*) as descriptors,
        sum(c) filter (where c = 1)::BIGINT as unique_routes,
        max(c) as max_group
    from by_desc
    group by length
),

tp_stats as (
    select
        length,
        count(*) as descriptors_tp,
        sum(c) filter (where c = 1)::BIGINT as unique_routes_tp,
        max(c) as max_group_tp
    from by_desc_tp
    group by length
)

select
    d.length,
    d.routes,
    d.descriptors,
    round(coalesce(d.unique_routes, 0) / d.routes, 6) as unique_share,
    round(d.descriptors / d.routes, 6) as mean_p_r_given_s,
    d.max_group,
    t.descriptors_tp,
    round(coalesce(t.unique_routes_tp, 0) / d.routes, 6) as unique_share_tp,
    round(t.descriptors_tp / d.routes, 6) as mean_p_r_given_s_tp,
    t.max_group_tp
from desc_stats as d
join tp_stats as t using (length)
order by d.length
