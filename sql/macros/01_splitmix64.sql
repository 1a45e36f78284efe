-- splitmix64(x): the splitmix64 finaliser over UBIGINT with wrapping (mod 2^64) arithmetic,
-- as bsdpipe.routes.splitmix64 (products taken in UHUGEINT, then reduced mod 2^64).
CREATE OR REPLACE MACRO _u64_mul(a, c) AS
    ((a::UHUGEINT * c::UHUGEINT) % 18446744073709551616::UHUGEINT)::UBIGINT;
CREATE OR REPLACE MACRO _u64_add(a, c) AS
    ((a::UHUGEINT + c::UHUGEINT) % 18446744073709551616::UHUGEINT)::UBIGINT;
CREATE OR REPLACE MACRO _splitmix64_b(z) AS
    _u64_mul(xor(z, z >> 27), 10723151780598845931::UBIGINT);
CREATE OR REPLACE MACRO _splitmix64_a(z) AS
    _u64_mul(xor(z, z >> 30), 13787848793156543929::UBIGINT);
CREATE OR REPLACE MACRO _splitmix64_c(z) AS xor(z, z >> 31);
CREATE OR REPLACE MACRO splitmix64(x) AS
    _splitmix64_c(_splitmix64_b(_splitmix64_a(_u64_add(x::UBIGINT, 11400714819323198485::UBIGINT))));
