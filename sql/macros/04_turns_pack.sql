-- turns_pack('0100') -> tp UBIGINT: bit i set when character i+1 is '1' (the turn between
-- steps i and i+1), as the routes files' tp column; '' -> 0; NULL unless only 0/1 (<= 63).
CREATE OR REPLACE MACRO turns_pack(turns) AS (
    CASE WHEN trim(turns) = '' THEN 0::UBIGINT
         WHEN regexp_full_match(trim(turns), '[01]{1,63}') THEN
             list_sum(list_transform(string_split(trim(turns), ''), lambda c, i:
                 CASE WHEN c = '1' THEN 1::UBIGINT << (i - 1) ELSE 0::UBIGINT END))::UBIGINT
    END
);
