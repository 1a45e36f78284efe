-- bsd_pack('0000,0101,...') -> {d0, d1, d2, n}: a route descriptor packed as the routes files
-- store it: step i's BSD (i = 0, 1, ...) at bits [4i, 4i+4) of the 192-bit d0 | d1 << 64 |
-- d2 << 128; n = number of steps (at most 48). A step that is not 4 binary digits makes the
-- whole result NULL.
CREATE OR REPLACE MACRO _bsd_word(steps, w) AS
    coalesce(list_sum(list_transform(steps, lambda x, i:
        CASE WHEN (i - 1) // 16 = w THEN bsd_code(x)::UBIGINT << (4 * ((i - 1) % 16))
             ELSE 0::UBIGINT END))::UBIGINT, 0::UBIGINT);
CREATE OR REPLACE MACRO _bsd_pack(steps) AS
    CASE WHEN len(steps) BETWEEN 1 AND 48
              AND list_bool_and(list_transform(steps, lambda x: bsd_code(x) IS NOT NULL))
         THEN {'d0': _bsd_word(steps, 0), 'd1': _bsd_word(steps, 1), 'd2': _bsd_word(steps, 2),
               'n': len(steps)::INTEGER} END;
CREATE OR REPLACE MACRO bsd_pack(seq) AS
    _bsd_pack(list_filter(regexp_split_to_array(trim(seq), '[,\s]+'), lambda x: x <> ''));
