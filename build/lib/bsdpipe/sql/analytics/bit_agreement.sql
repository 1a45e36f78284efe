-- Per-bit agreement of an estimates table with the ground truth (F, B, L, R and the whole BSD)
-- param estimates: varchar -- estimates table name (estimates/<name>.parquet)
--
-- Joined on node_id. For each bit: confusion counts, agreement = (tp + tn) / nodes, precision,
-- recall and the ground-truth positive rate. Row 'FBLR' counts a node as agreeing when all four
-- bits agree (tp/fp/fn/tn are not defined for it). Estimated nodes missing from the graph are
-- counted in `unmatched`.
with est as (
    select node_id, bsd from estimates where name = $estimates
),

pairs as (
    select n.bsd as truth, e.bsd as est
    from est as e
    join nodes as n on n.node_id = e.node_id
),

bits as (
    select * from (values
        (0, 3, 'F', 'junction front'),
        (1, 2, 'B', 'junction back'),
        (2, 1, 'L', 'gap left'),
        (3, 0, 'R', 'gap right')
    ) as b(ord, bit, name, feature)
),

per_bit as (
    select
        b.ord, b.name, b.feature,
        count(*) as nodes,
        count(*) filter (where (p.truth >> b.bit) & 1 = 1 and (p.est >> b.bit) & 1 = 1) as tp,
        count(*) filter (where (p.truth >> b.bit) & 1 = 0 and (p.est >> b.bit) & 1 = 1) as fp,
        count(*) filter (where (p.truth >> b.bit) & 1 = 1 and (p.est >> b.bit) & 1 = 0) as fn,
        count(*) filter (where (p.truth >> b.bit) & 1 = 0 and (p.est >> b.bit) & 1 = 0) as tn
    from pairs as p
    cross join bits as b
    group by b.ord, b.name, b.feature
),

whole as (
    select
        4 as ord, 'FBLR' as name, 'all four bits' as feature,
        count(*) as nodes,
        null::BIGINT as tp, null::BIGINT as fp, null::BIGINT as fn,
        null::BIGINT as tn,
        count(*) filter (where truth = est) as agree
    from pairs
),

unmatched as (
    select count(*) as n from est where node_id not in (select node_id from nodes)
),

combined as (
    select ord, name, feature, nodes, tp, fp, fn, tn, (tp + tn) as agree from per_bit
    union all
    select ord, name, feature, nodes, tp, fp, fn, tn, agree from whole
)

select
    name, feature, nodes, tp, fp, fn, tn,
    round(agree / nullif(nodes, 0), 4) as agreement,
    round(tp / nullif(tp + fp, 0), 4) as "precision",
    round(tp / nullif(tp + fn, 0), 4) as recall,
    round((tp + fn) / nullif(nodes, 0), 4) as truth_rate,
    (select n from unmatched) as unmatched
from combined
order by ord
