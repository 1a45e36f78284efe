-- Junction vertices of the whole road network: (node, vertex layer) where >= 3 segment ends
-- meet (1 at a way's first or last node, 2 inside a way) and a visible way is incident
-- param path: varchar -- the map stage's incidence spill (Parquet files: idx, ref, lon, lat,
--                        layer, is_end, vis; one row per (node, way) incidence)
-- table vl_fix (idx, vl): the vertex layer of the incidences at nodes with several layers
--                         (every other incidence's vertex layer is its way's layer)
--
-- Only nodes with two or more incidences can be junctions, so only they are grouped.
with incidence as (
    select * from read_parquet($path)
),

shared as (
    select ref from incidence group by ref having count(*) >= 2
),

vertex as (
    select
        i.idx, i.ref, coalesce(f.vl, i.layer) as vl, i.layer, i.is_end, i.vis, i.lon, i.lat
    from incidence as i
    left join vl_fix as f on f.idx = i.idx
    where i.ref in (select ref from shared)
)

select
    ref,
    vl,
    sum(if(is_end, 1, 2))::bigint as degree,
    arg_min(lon, idx) as lon,
    arg_min(lat, idx) as lat,
    list_sort(list(distinct layer)) as layers
from vertex
group by ref, vl
having sum(if(is_end, 1, 2)) >= 3 and bool_or(vis)
order by ref, vl
