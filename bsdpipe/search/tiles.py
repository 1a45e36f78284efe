"""Sizes shared by the scan kernels (``search.fastscan``, ``search.indexkernels``) and the
index that calls them (``search.index``), in a module without numba."""

#: rows per tile of the distance pass over a turn pattern's run (the uint8 buffer and the
#: tile's rows stay in L1)
TILE = 512
#: rows per tile of an unfiltered scan (``fastscan.scan_range``): each tile costs a fixed
#: ~30 ns besides its rows (its loop, minimum and threshold test), and a scan of a table
#: meets few tiles that hold a candidate; measured one thread over London's 393,460 routes
#: of 40 nodes (2-core test machine, load 6.6): 0.132 ms at 512 rows, 0.116 at 1024, 0.113 at
#: 2048, 0.119 at 4096 (the xor floor over the same columns 0.094 ms)
SCAN_TILE = 2048
#: queries of one turn pattern that scan its run together, tile by tile
GROUP = 32
