-- route_nodes(start, path, n) -> table (step, node_id, location_id, bsd): the nodes of the route
-- key (start, path) of n nodes. The key is decoded like bsdpipe.routes.decode: at each step the
-- choice index is path % outdeg(node) among the node's out-edges sorted by dst, then
-- path //= outdeg(node) (view route_csr); a key that does not describe a route of n nodes
-- (a dead end first, or path code left over) gives no rows.
-- Example: SELECT * FROM route_nodes(12, 5, 4).
CREATE OR REPLACE VIEW route_csr AS
    SELECT src, dst, turn,
           (row_number() OVER (PARTITION BY src ORDER BY dst) - 1)::UBIGINT AS choice,
           (count(*) OVER (PARTITION BY src))::UBIGINT AS outdeg
    FROM edges;
CREATE OR REPLACE MACRO route_nodes(r_start, r_path, r_len) AS TABLE
    WITH RECURSIVE walk(step, node_id, rest) AS (
        SELECT 0, r_start::INTEGER, r_path::UBIGINT
        UNION ALL
        SELECT w.step + 1, c.dst, w.rest // c.outdeg
        FROM walk w JOIN route_csr c ON c.src = w.node_id AND c.choice = w.rest % c.outdeg
        WHERE w.step + 1 < r_len
    )
    SELECT w.step::INTEGER AS step, w.node_id, n.location_id, n.bsd
    FROM walk w JOIN nodes n ON n.node_id = w.node_id
    WHERE (SELECT count(*) FROM walk) = r_len               -- no dead end before n nodes
      AND (SELECT rest FROM walk WHERE step = r_len - 1) = 0  -- the path code is used up
    ORDER BY w.step;
