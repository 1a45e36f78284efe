-- route_hamming(d0, d1, d2, q) -> INTEGER: Hamming distance between a stored route descriptor
-- and a packed query q = bsd_pack(...) (use with routes of q.n nodes).
CREATE OR REPLACE MACRO route_hamming(d0, d1, d2, q) AS
    (bit_count(xor(d0, q.d0)) + bit_count(xor(d1, q.d1)) + bit_count(xor(d2, q.d2)))::INTEGER;
