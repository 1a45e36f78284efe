"""The multi-task model fused for inference: batch-norm folding on a hand-made case, the
same logits as the training code's path (trunk activations, then the heads) on the
pretrained backbone, and a capture's numbers independent of the batch it comes in."""

from __future__ import annotations

import numpy as np
import pytest

from bsdpipe.vision import backbone as bb
from bsdpipe.vision import fused
from bsdpipe.vision import multitask as mt

torch = pytest.importorskip("torch")


def test_folded_batch_norm_equals_the_convolution_then_the_norm():
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(6, 6, 3, stride=2, groups=6, bias=False)
    bn = torch.nn.BatchNorm2d(6, eps=1e-3)
    with torch.no_grad():  # statistics far from the identity
        bn.running_mean.uniform_(-2, 2)
        bn.running_var.uniform_(0.1, 4)
        bn.weight.uniform_(-2, 2)
        bn.bias.uniform_(-1, 1)
    bn.eval()
    x = torch.randn(3, 6, 9, 9)
    with torch.inference_mode():
        assert torch.allclose(fused.fold_bn(conv, bn)(x), bn(conv(x)), atol=1e-5)


def test_same_padding_as_tensorflow():
    # (left, right, top, bottom): stride 1 odd kernels symmetric; stride 2 the extra pixel last
    assert fused.same_pad(3, 1, 64) == (1, 1, 1, 1)
    assert fused.same_pad(5, 1, 8) == (2, 2, 2, 2)
    assert fused.same_pad(3, 2, 128) == (0, 1, 0, 1)
    assert fused.same_pad(5, 2, 32) == (1, 2, 1, 2)
    assert fused.same_pad(3, 2, 65) == (1, 1, 1, 1)


@pytest.mark.parametrize("size,start", [(64, 14), (96, 11)])
def test_fused_network_gives_the_reference_logits(size, start):
    torch.manual_seed(1)
    net = bb.load_backbone()
    spec = mt.HeadSpec(layers=("tree", "road", "open"), start=start, hidden=32, trainable=1)
    heads = mt.build_heads(spec, net).eval()
    fnet = fused.build(net, heads, start, size)
    x = np.random.default_rng(2).integers(0, 255, (7, 4, size, size, 3), dtype=np.uint8)
    ref = mt.predict_logits(heads, mt.trunk_activations(net, x.reshape(-1, size, size, 3), start))
    got = fused.run(fnet, len(x), lambda i, j: x[i:j], size, workers=2)
    assert set(got) == set(ref) == {"bsd", "tree", "road", "open"}
    for k in ref:
        assert got[k].shape == ref[k].shape
        assert np.abs(got[k] - ref[k]).max() < 2e-3, k
    # the same capture alone, in another chunk position, on one worker: the same bytes
    for i in (0, 5, 6):
        one = fused.run(fnet, 1, lambda a, b, i=i: x[i:i + 1], size, workers=1)
        assert all(np.array_equal(one[k][0], got[k][i]) for k in got)
    empty = fused.run(fnet, 0, lambda i, j: x[i:j], size)
    assert empty["bsd"].shape == (0, 4) and empty["road"].shape == (0, 4)
