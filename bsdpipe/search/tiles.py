"""Sizes shared by the scan kernels (``search.fastscan``, ``search.indexkernels``) and the
index that calls them (``search.index``), in a module without numba."""

#: rows per tile of the distance pass (the uint8 buffer and the tile's rows stay in L1)
TILE = 512
#: queries of one turn pattern that scan its run together, tile by tile
GROUP = 32
