"""The multi-task model as one network for classification: batch-norm folded, chunks of 16 crops.

Training runs the backbone in two halves (:mod:`bsdpipe.vision.multitask`: a frozen trunk
whose activations are cached as float16, a trained tail with the heads). Classification
needs neither the cache nor batch-norm layers, so :func:`build` makes one inference
network from a trained model:

- every batch-norm is folded into the convolution before it (weights scaled per output
  channel, a bias added): one operation instead of two over each activation;
- ReLU6 runs in place, and stride-1 depthwise convolutions take TensorFlow's "same" padding
  inside the convolution (symmetric for odd kernels) instead of a padded copy;
- the activation entering the first trained block is rounded to float16 and back, as the
  training cache stored it, so the heads see the numbers they were trained on;
- the heads are the trained model's own modules (:meth:`multitask.Heads.from_pooled`).

Measured (``bsdpipe bench vision --only inference --eyes-model n-ft2 --eyes-set v-heldout``,
128 px, every head, load 7-15): 16-18 ms of CPU a capture on one thread against 49-68 ms
for the training code's path, and on all 1,500 captures of the set the calibrated
probabilities within 5.3e-5 of it with every decision the same.

:func:`run` classifies captures in chunks of ``CHUNK_CAPTURES`` captures (16 crops),
the last chunk padded with blank captures: every forward pass has the same shape, so a
capture's numbers never depend on the others classified with it (oneDNN picks its
convolution kernels by batch size: 4 and 12 crops gave other last bits than 16 and 32), and the
largest activation (16 x 96 x 64 x 64 float32 at 128 px, 25 MB) stays under glibc's
32 MB mmap threshold, so the buffers are reused instead of being mapped and page-faulted
afresh on every pass (at 128 crops a pass that system time exceeded the compute). Chunks
go to ``workers`` threads, each running torch on one thread: on a 2-core machine shared
with other work, two threads inside each operation spin and wait on each other.

Two workers each hold a chunk's buffers, and glibc then trims and re-maps the heap between
chunks (measured 1,400-3,000 minor page faults and 3.3 ms of system time a capture beside
12-15 ms of user time, 2 workers, load 10): :func:`keep_heap` fixes the mmap threshold at
32 MB and the trim threshold at 256 MB for the process, unless the environment already
sets glibc's malloc thresholds, and the worker threads are kept for the process (one pool
per worker count), so their malloc arenas are too. ``bsdpipe classify --threads 2`` on 1,500
captures: 5.0 s of system time before, 1.6 s after (peak RSS 0.81 GB; a trim threshold of
64 MB: 4.6 s, 0.76 GB; threads made per call: 2.8 s, 1.65 GB), at load 10-14.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from typing import Any

import numpy as np

from bsdpipe.vision import backbone as bb

#: captures (of 4 crops) per forward pass
CHUNK_CAPTURES = 4
#: glibc ``mallopt`` parameters and the values :func:`keep_heap` sets
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD = 32 << 20
TRIM_THRESHOLD = 256 << 20
_HEAP_KEPT: list[bool] = []


def keep_heap() -> bool:
    """Set glibc's mmap and trim thresholds for this process (once; not where the
    environment sets ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` or outside
    glibc); whether they are set."""
    import ctypes
    import os
    import sys

    if _HEAP_KEPT:
        return _HEAP_KEPT[0]
    ok = False
    env = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
    if sys.platform.startswith("linux") and not any(k in os.environ for k in env):
        try:
            mallopt = ctypes.CDLL(None).mallopt
        except (OSError, AttributeError):  # not glibc
            mallopt = None
        if mallopt is not None:
            ok = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and \
                bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    _HEAP_KEPT.append(ok)
    return ok


def _torch():
    import torch

    return torch


def fold_bn(conv: Any, bn: Any) -> Any:
    """A convolution with a bias equal to ``bn(conv(x))`` in eval mode."""
    torch = _torch()
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    out = torch.nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride,
                          conv.padding, groups=conv.groups, bias=True)
    with torch.no_grad():
        w = conv.weight.detach() * scale[:, None, None, None]
        b = bn.bias.detach() - bn.running_mean * scale
        if conv.bias is not None:
            b = b + conv.bias.detach() * scale
        out.weight.copy_(w)
        out.bias.copy_(b)
    return out


def same_pad(k: int, s: int, size: int) -> tuple[int, int, int, int]:
    """TensorFlow "same" padding (left, right, top, bottom) of a square ``size`` input."""
    p = max((-(-size // s) - 1) * s + k - size, 0)
    return (p // 2, p - p // 2, p // 2, p - p // 2)


def build(backbone: Any, heads: Any, start: int, size: int) -> Any:
    """The inference network of a trained model (``heads`` from
    :func:`multitask.build_heads`, its trunk ``backbone``) for ``size`` px crops: input the
    (4n, 3, S, S) normalised crops of n captures, output the heads' logits as
    ``heads(trunk(x))``."""
    torch = _torch()
    nn = torch.nn
    F = torch.nn.functional

    def conv_same(conv: Any, bn: Any, size: int) -> tuple[Any, tuple[int, ...] | None]:
        c = fold_bn(conv, bn)
        k, s = conv.kernel_size[0], conv.stride[0]
        pad = same_pad(k, s, size)
        if s == 1 and pad[0] == pad[1]:
            c.padding = (pad[0], pad[0])
            return c, None
        return c, (pad if any(pad) else None)

    class Block(nn.Module):
        def __init__(self, b: Any, size: int) -> None:
            super().__init__()
            self.expand = fold_bn(b._expand_conv, b._bn0) if b.expand else None
            self.dw, self.pad = conv_same(b._depthwise_conv, b._bn1, size)
            self.project = fold_bn(b._project_conv, b._bn2)
            self.skip = b.skip

        def forward(self, x):
            h = x
            if self.expand is not None:
                h = F.relu6(self.expand(h), inplace=True)
            if self.pad is not None:
                h = F.pad(h, self.pad)
            h = F.relu6(self.dw(h), inplace=True)
            h = self.project(h)
            return h + x if self.skip else h

    class Fused(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.stem, self.stem_pad = conv_same(backbone._conv_stem, backbone._bn0, size)
            s = -(-size // 2)
            blocks = []
            for b in [*backbone._blocks[:start], *heads.tail._blocks]:
                blocks.append(Block(b, s))
                s = -(-s // b._depthwise_conv.stride[0])
            self.blocks = nn.ModuleList(blocks)
            self.start = start
            self.head = fold_bn(heads.tail._conv_head, heads.tail._bn1)
            self.heads = heads

        def forward(self, x):
            if self.stem_pad is not None:
                x = F.pad(x, self.stem_pad)
            x = F.relu6(self.stem(x), inplace=True)
            for i, b in enumerate(self.blocks):
                if i == self.start:  # the training cache's float16 boundary
                    x = x.to(torch.float16).to(torch.float32)
                x = b(x)
            f = F.relu6(self.head(x), inplace=True)
            with torch.autocast("cpu", enabled=False):  # pooling and heads in float32
                return self.heads.from_pooled(self.heads.pool(f.float()))

    return Fused().eval().to(memory_format=torch.channels_last)


#: what :func:`run` can compute in
PRECISIONS = ("fp32", "bf16")


def check_precision(precision: str) -> None:
    if precision not in PRECISIONS:
        from bsdpipe.core.errors import ConfigError

        raise ConfigError(f"precision {precision!r}: expected one of {list(PRECISIONS)}.")


@lru_cache(maxsize=4)
def _pool(workers: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=workers, thread_name_prefix="fused")


def run(net: Any, n: int, load: Callable[[int, int], np.ndarray], size: int,
        workers: int = 1, precision: str = "fp32") -> dict[str, np.ndarray]:
    """Every head's logits of ``n`` captures; ``load(i, j)`` gives captures ``i .. j-1`` as
    (j - i, 4, S, S, 3) uint8 RGB (called in the worker threads: decoding runs in parallel
    too). Chunks of ``CHUNK_CAPTURES`` captures, the last one padded. ``precision``
    ``bf16`` runs the network under torch's CPU autocast to bfloat16 (the logits returned
    as float32)."""
    torch = _torch()
    check_precision(precision)
    keep_heap()
    c = CHUNK_CAPTURES
    spans = [(i, min(i + c, n)) for i in range(0, n, c)]

    def one(span: tuple[int, int]) -> dict[str, np.ndarray]:
        i, j = span
        x = np.asarray(load(i, j), np.uint8)
        if len(x) < c:
            x = np.concatenate([x, np.zeros((c - len(x), *x.shape[1:]), np.uint8)])
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16,
                                                    enabled=precision == "bf16"):
            out = net(bb.normalise(x.reshape(-1, size, size, 3)))
        return {k: v[:j - i].float().numpy().copy() for k, v in out.items()}

    if workers > 1 and len(spans) > 1:
        parts = list(_pool(workers).map(one, spans))
    else:
        parts = [one(s) for s in spans]
    if not parts:
        with torch.inference_mode():
            empty = net(bb.normalise(np.zeros((c * 4, size, size, 3), np.uint8)))
        return {k: v[:0].numpy().copy() for k, v in empty.items()}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
