-- Top-k routes of one length with the exact turn pattern, by Hamming distance.
-- Reads only the hive partition length=$length/bucket=$bucket (bucket = bucket_of(tp)), and
-- within its files only the row groups whose tp min/max statistics can hold $tp.
-- Total order for ties: (hamming, start, path) ascending.
-- Parameters: $glob (routes/length=*/bucket=*/part-*.parquet), $length, $bucket, $tp,
-- $q0, $q1, $q2 (the packed query descriptor words), $k.
with source as (
    select start, path, d0, d1, d2
    from read_parquet($glob, hive_partitioning = true,
                      hive_types = {'length': INTEGER, 'bucket': INTEGER})
    where length = $length
      and bucket = $bucket
      and tp = $tp::UBIGINT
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
