-- Routes of one length scored by a log-likelihood (fixed point, lower = more likely) instead
-- of the Hamming distance: per term t (a BSD bit type, or a confidence level of soft
-- probabilities) w_miss_t * bit_count(d & ~q & mask_t) + w_false_t * bit_count(~d & q & mask_t),
-- summed over the three descriptor words. Up to 4 terms; an unused term has mask 0.
-- Optional exact turn pattern: $any_tp = false reads only hive partition bucket = $bucket
-- (bucket_of(tp)) and rows with tp = $tp. Total order: (cost, start, path). $k NULL = all rows.
-- Parameters: $glob, $length, $any_tp, $bucket, $tp, $q0..$q2, $m{t}_{0..2}, $wm{t}, $wf{t}
-- (t = 0..3), $k.
with source as (
    select start, path, d0, d1, d2
    from read_parquet($glob, hive_partitioning = true,
                      hive_types = {'length': INTEGER, 'bucket': INTEGER})
    where length = $length
      and ($any_tp or bucket = $bucket)
      and ($any_tp or tp = $tp::UBIGINT)
),

counts as (
    select
        start,
        path,
        bit_count(d0 & ~$q0::UBIGINT & $m0_0::UBIGINT) + bit_count(d1 & ~$q1::UBIGINT & $m0_1::UBIGINT)
            + bit_count(d2 & ~$q2::UBIGINT & $m0_2::UBIGINT) as miss0,
        bit_count(~d0 & $q0::UBIGINT & $m0_0::UBIGINT) + bit_count(~d1 & $q1::UBIGINT & $m0_1::UBIGINT)
            + bit_count(~d2 & $q2::UBIGINT & $m0_2::UBIGINT) as false0,
        bit_count(d0 & ~$q0::UBIGINT & $m1_0::UBIGINT) + bit_count(d1 & ~$q1::UBIGINT & $m1_1::UBIGINT)
            + bit_count(d2 & ~$q2::UBIGINT & $m1_2::UBIGINT) as miss1,
        bit_count(~d0 & $q0::UBIGINT & $m1_0::UBIGINT) + bit_count(~d1 & $q1::UBIGINT & $m1_1::UBIGINT)
            + bit_count(~d2 & $q2::UBIGINT & $m1_2::UBIGINT) as false1,
        bit_count(d0 & ~$q0::UBIGINT & $m2_0::UBIGINT) + bit_count(d1 & ~$q1::UBIGINT & $m2_1::UBIGINT)
            + bit_count(d2 & ~$q2::UBIGINT & $m2_2::UBIGINT) as miss2,
        bit_count(~d0 & $q0::UBIGINT & $m2_0::UBIGINT) + bit_count(~d1 & $q1::UBIGINT & $m2_1::UBIGINT)
            + bit_count(~d2 & $q2::UBIGINT & $m2_2::UBIGINT) as false2,
        bit_count(d0 & ~$q0::UBIGINT & $m3_0::UBIGINT) + bit_count(d1 & ~$q1::UBIGINT & $m3_1::UBIGINT)
            + bit_count(d2 & ~$q2::UBIGINT & $m3_2::UBIGINT) as miss3,
        bit_count(~d0 & $q0::UBIGINT & $m3_0::UBIGINT) + bit_count(~d1 & $q1::UBIGINT & $m3_1::UBIGINT)
            + bit_count(~d2 & $q2::UBIGINT & $m3_2::UBIGINT) as false3
    from source
),

scored as (
    select
        start,
        path,
        $wm0::BIGINT * miss0 + $wf0::BIGINT * false0
            + $wm1::BIGINT * miss1 + $wf1::BIGINT * false1
            + $wm2::BIGINT * miss2 + $wf2::BIGINT * false2
            + $wm3::BIGINT * miss3 + $wf3::BIGINT * false3 as cost
    from counts
)

select start, path, cost
from scored
order by cost, start, path
limit $k
