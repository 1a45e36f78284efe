-- Histogram of the 16 BSD patterns (FBLR), ground truth vs an estimates table: the paper's Figure 4
-- param estimates: varchar = null -- estimates table name (estimates/<name>.parquet); null: ground truth only
-- param matched: boolean = false -- count ground truth only over the nodes the estimates table covers
--
-- One row per pattern, all 16 shown (zero counts included). A node is a directed location, so
-- each two-way location contributes its pattern and the reversed one (F<->B, L<->R).
with patterns as (
    select p::UTINYINT as bsd from range(16) as t(p)
),

est as (
    select node_id, bsd from estimates where name = $estimates
),

truth_nodes as (
    select n.node_id, n.bsd
    from nodes as n
    where not $matched or n.node_id in (select node_id from est)
),

truth as (
    select bsd, count(*) as n from truth_nodes group by bsd
),

estimated as (
    select bsd, count(*) as n from est group by bsd
),

totals as (
    select
        (select count(*) from truth_nodes) as n_truth,
        (select count(*) from est) as n_est
)

select
    lpad(bin(p.bsd::INTEGER), 4, '0') as pattern,
    p.bsd,
    coalesce(t.n, 0) as truth,
    round(coalesce(t.n, 0) / nullif(totals.n_truth, 0), 4) as truth_share,
    case when $estimates is null then null else coalesce(e.n, 0) end as estimated,
    case when $estimates is null then null
         else round(coalesce(e.n, 0) / nullif(totals.n_est, 0), 4) end as estimated_share
from patterns as p
cross join totals
left join truth as t on t.bsd = p.bsd
left join estimated as e on e.bsd = p.bsd
order by p.bsd
