-- Top-k routes of one length by Hamming distance, no turn filter (every bucket of the length).
-- Total order for ties: (hamming, start, path) ascending.
-- Parameters: $glob, $length, $q0, $q1, $q2, $k.
with source as (
    select start, path, d0, d1, d2
    from read_parquet($glob, hive_partitioning = true,
                      hive_types = {'length': INTEGER, 'bucket': INTEGER})
    where length = $length
),

scored as (
    select
        start,
        path,
        bit_count(xor(d0, $q0::UBIGINT))
            + bit_count(xor(d1, $q1::UBIGINT))
            + bit_count(xor(d2, $q2::UBIGINT)) as hamming
    from source
)

select start, path, hamming
from scored
order by hamming, start, path
limit $k
