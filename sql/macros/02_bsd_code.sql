-- bsd_code('0101') -> 5: one 4-bit binary semantic descriptor written F B L R (junction front,
-- junction back, gap left, gap right) as a UTINYINT (bit3 F .. bit0 R); NULL unless 4 of 0/1.
-- bsd_str(5) -> '0101' is the inverse.
CREATE OR REPLACE MACRO bsd_code(code) AS (
    CASE WHEN regexp_full_match(trim(code), '[01]{4}') THEN
        ((substr(trim(code), 1, 1) = '1')::INTEGER * 8 + (substr(trim(code), 2, 1) = '1')::INTEGER * 4
         + (substr(trim(code), 3, 1) = '1')::INTEGER * 2 + (substr(trim(code), 4, 1) = '1')::INTEGER)::UTINYINT
    END
);
CREATE OR REPLACE MACRO bsd_str(b) AS
    concat((b::INTEGER >> 3) & 1, (b::INTEGER >> 2) & 1, (b::INTEGER >> 1) & 1, b::INTEGER & 1);
