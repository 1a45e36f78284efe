-- A graph stage's scratch spill (segment ends, edges across vertices or node BSDs) in key order
-- param path: varchar -- the spill's Parquet file (a column key, int64)
--
-- Sorted out of core under the connection's memory limit; read back a batch at a time.
with spill as (
    select * from read_parquet($path)
)

select * from spill
order by key
