-- The road incidences at OSM nodes where ways on several layers meet (their vertex layers
-- are resolved in Python, `osm.vertex_layers`)
-- param path: varchar -- the map stage's incidence spill (Parquet files: idx, ref, lon, lat,
--                        layer, is_end, vis; one row per (node, way) incidence)
with incidence as (
    select idx, ref, layer, is_end from read_parquet($path)
),

multi as (
    select ref from incidence group by ref having count(distinct layer) > 1
)

select idx, ref, layer, is_end
from incidence
where ref in (select ref from multi)
order by idx
