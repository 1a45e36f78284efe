-- A graph stage's scratch spill (nodes or buildings keyed by descriptor tile) in tile order
-- param path: varchar -- the spill's Parquet file (columns tile, id, ...)
--
-- Sorted out of core under the connection's memory limit; read back a batch at a time.
with spill as (
    select * from read_parquet($path)
)

select * from spill
order by tile, id
