-- route_bucket(tp, n) -> INTEGER: the hive bucket holding routes of n nodes with turn pattern
-- tp: splitmix64(tp) % n_buckets(n), n_buckets from the view route_lengths (the manifest).
-- Filter `WHERE length = n AND bucket = route_bucket(tp, n) AND tp = ...` reads one file.
CREATE OR REPLACE MACRO route_bucket(tp, n) AS (
    SELECT (splitmix64(tp) % l.n_buckets::UBIGINT)::INTEGER FROM route_lengths l WHERE l.length = n
);
