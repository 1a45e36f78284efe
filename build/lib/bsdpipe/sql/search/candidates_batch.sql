-- Top-k routes for many queries of one length at once, each with its exact turn pattern.
-- The queries come from the registered table search_queries(qid, tp, q0, q1, q2); the join on
-- tp becomes a dynamic filter on the Parquet scan (row groups pruned by tp statistics).
-- Per query the k best by the total order (hamming, start, path), streamed by min_by(.., k).
-- Parameters: $glob, $length, $k.
with queries as (
    select qid, tp, q0, q1, q2
    from search_queries
),

source as (
    select start, path, tp, d0, d1, d2
    from read_parquet($glob, hive_partitioning = true,
                      hive_types = {'length': INTEGER, 'bucket': INTEGER})
    where length = $length
),

scored as (
    select
        q.qid,
        s.start,
        s.path,
        bit_count(xor(s.d0, q.q0)) + bit_count(xor(s.d1, q.q1))
            + bit_count(xor(s.d2, q.q2)) as hamming
    from queries as q
    inner join source as s on s.tp = q.tp
),

best as (
    select
        qid,
        min_by({'start': start, 'path': path, 'hamming': hamming},
               {'hamming': hamming, 'start': start, 'path': path}, $k) as top
    from scored
    group by qid
)

select qid, unnest(top, recursive := true)
from best
