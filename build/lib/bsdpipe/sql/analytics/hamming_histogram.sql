-- Hamming-distance histogram of one query descriptor against all routes of its length, optionally only those with its turn pattern: the paper's Figure 8
-- param query: bsdseq -- the query route descriptor, e.g. '0000,0101,1000' (its length selects the routes)
-- param turns: turns = null -- the query's turn pattern ('01..', one per transition); null: no turn filter
-- param start: integer = null -- optional key of the true route (start node) to mark its bin
-- param path: ubigint = null -- optional key of the true route (path code) to mark its bin
--
-- One row per distance with routes > 0; `cumulative` = routes at this distance or closer;
-- `true_route` is true in the bin holding the route (start, path) when both are given.
with candidates as (
    select
        start,
        path,
        bit_count(xor(d0, $query_d0::UBIGINT))
        + bit_count(xor(d1, $query_d1::UBIGINT))
        + bit_count(xor(d2, $query_d2::UBIGINT)) as hamming
    from routes
    where length = $query_len
      and ($turns_tp is null or tp = $turns_tp::UBIGINT)
),

truth as (
    select min(hamming) as hamming
    from candidates
    where start = $start and path = $path::UBIGINT
)

select
    c.hamming,
    count(*) as routes,
    (sum(count(*)) over (order by c.hamming))::BIGINT as cumulative,
    coalesce(c.hamming = (select hamming from truth), false) as true_route
from candidates as c
group by c.hamming
order by c.hamming
