"""Multi-task heads over a pretrained backbone: the 4 BSD bits and the map layers a view shows.

A capture is its four crops in FBLR order. Each crop goes through the EfficientNet-Lite0
backbone (:mod:`bsdpipe.vision.backbone`): the blocks before ``start`` run once per crop
(their activations are cached), the blocks from ``start`` on run in every step, and of
those the last ``trainable`` blocks (and the head convolution, unless ``trainable = 0``: a
frozen backbone, heads only) are trained with the heads. The
head convolution's (1280, h, w) map is pooled to its mean and a ``pool_grid`` grid of rows x
columns (2 x 2 by default: 6,400 values) and projected to a ``hidden``-wide crop embedding
(ReLU, dropout) shared by every head:

- ``junc``: one logit per front / back crop (bits F, B; one head for both views);
- ``gap``: one logit per left / right crop (bits L, R; one head for both views); with
  ``context`` each of these reads the capture's other crops too (``Heads.bit_input``);
- ``open`` (optional): one logit per left / right crop (the ``open`` layer's sides);
- capture layers (optional: ``road``, ``oneway``, ``lanes``, ``signals``, ``crossing``,
  ``tree``, ``shop``, ``height``): one softmax over the layer's values from the four crop
  embeddings side by side;
- ``jband`` (optional, training only: ``junction_bands``): per front / back crop one logit per
  band edge ``t`` of "the nearest junction by the F / B rule lies within ``t`` m"
  (:func:`bsdpipe.stages.descriptors.junction_distances`): graded targets around the
  label's own 30 m edge (a junction 32 m ahead is a near miss, one 80 m ahead is not), so
  the embedding learns how far a junction is, not only which side of the line;
- ``gray`` (optional, training only: ``gap_rays``): per left / right crop one logit per ray
  of the gap label (19 every 5 deg across the crop) for "the ray meets a wall within 30 m"
  and one per pair of neighbouring rays for "their first walls belong to two buildings that
  do not touch": the two things the label's rule reads, each ray in its place (a mirrored
  crop reverses the ray order).

Losses are class-balanced (each class weighs as much in total), so the decision ``logit >= 0``
(``argmax``) targets balanced accuracy. Probabilities are calibrated after training by one
temperature per head, fitted on a validation city (its crops unused in training) by
minimising the negative log-likelihood over ``log T`` (continuous, no grid). The model file
keeps the temperatures and each head's confusion on the validation city.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bsdpipe.vision import backbone as bb

log = logging.getLogger(__name__)

#: capture-level layers a head can learn, with their number of values
CAPTURE_LAYERS: dict[str, int] = {"road": 4, "oneway": 2, "lanes": 4, "signals": 2,
                                  "crossing": 2, "tree": 2, "shop": 2, "height": 4}
SIDE_LAYERS = ("open",)
POOL_GRID = (2, 2)
ARCH = "effnet-lite0"


def _torch():
    import torch

    return torch


@dataclass(frozen=True)
class HeadSpec:
    """What a multi-task model predicts and how it is shaped."""

    layers: tuple[str, ...] = ()
    start: int = bb.N_BLOCKS
    hidden: int = 256
    dropout: float = 0.3
    #: the last blocks trained (at most ``16 - start``); None: every block from ``start``
    trainable: int | None = None
    #: band edges (m) of the auxiliary junction-distance head; () : no such head
    junction_bands: tuple[float, ...] = ()
    #: the F / B and L / R logits read the capture's other crops too (:class:`Heads`)
    context: bool = False
    #: rays of the auxiliary gap-ray head (19 with the default label); 0: no such head
    gap_rays: int = 0
    #: rows x columns of the grid the head convolution's map is average-pooled to (beside
    #: its mean): more rows keep where in the crop a cue lies (a junction's opening against
    #: the 30 m line is a matter of rows)
    pool_grid: tuple[int, int] = POOL_GRID

    @property
    def n_trainable(self) -> int:
        return bb.N_BLOCKS - self.start if self.trainable is None else self.trainable

    def check(self) -> None:
        from bsdpipe.core.errors import ConfigError

        bad = [n for n in self.layers if n not in CAPTURE_LAYERS and n not in SIDE_LAYERS]
        if bad:
            raise ConfigError(f"train.layers: unknown layer(s) {bad}; a head can learn "
                              f"{sorted([*CAPTURE_LAYERS, *SIDE_LAYERS])}.")
        if any(b <= 0 for b in self.junction_bands) or \
                list(self.junction_bands) != sorted(set(self.junction_bands)):
            raise ConfigError(f"train.junction_bands: band edges must be increasing and > 0 "
                              f"metres, got {list(self.junction_bands)}.")
        if len(self.pool_grid) != 2 or not all(1 <= int(k) <= 8 for k in self.pool_grid):
            raise ConfigError(f"train.pool_grid: rows and columns must be two integers in "
                              f"1..8, got {list(self.pool_grid)}.")
        if not 0 <= self.start <= bb.N_BLOCKS or not 0 <= self.n_trainable <= bb.N_BLOCKS - \
                self.start:
            raise ConfigError(f"train.finetune_blocks: {self.n_trainable} trained blocks "
                              f"after start block {self.start} do not fit the "
                              f"{bb.N_BLOCKS} blocks.")

    @property
    def capture_layers(self) -> tuple[str, ...]:
        return tuple(n for n in self.layers if n in CAPTURE_LAYERS)

    @property
    def side_layers(self) -> tuple[str, ...]:
        return tuple(n for n in self.layers if n in SIDE_LAYERS)

    def to_meta(self) -> dict[str, Any]:
        return {"layers": list(self.layers), "start": self.start, "hidden": self.hidden,
                "dropout": self.dropout, "trainable": self.n_trainable,
                "junction_bands": list(self.junction_bands), "context": self.context,
                "gap_rays": self.gap_rays, "pool_grid": list(self.pool_grid)}


def build_heads(spec: HeadSpec, backbone: Any | None = None):
    """The trainable part: the backbone's tail (blocks ``spec.start`` on, copied from
    ``backbone``) + embedding + heads, as a torch module whose input is the trunk's
    activation of (n, 4) crops flattened to (4n, C, h, w)."""
    torch = _torch()
    nn = torch.nn
    import copy

    class Heads(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            net = backbone if backbone is not None else bb.build_backbone()
            self.start = spec.start
            self.tail = copy.deepcopy(net)
            # keep only what the tail runs: blocks from start on and the head convolution
            self.tail._conv_stem = None
            self.tail._bn0 = None
            self.tail._blocks = nn.ModuleList(list(self.tail._blocks)[spec.start:])
            d = bb.FEATURES * (1 + spec.pool_grid[0] * spec.pool_grid[1])
            self.embed = nn.Sequential(nn.Linear(d, spec.hidden), nn.ReLU(),
                                       nn.Dropout(spec.dropout))
            width = (3 if spec.context else 1) * spec.hidden
            self.junc = nn.Linear(width, 1)
            self.gap = nn.Linear(width, 1)
            self.side = nn.ModuleDict({n: nn.Linear(spec.hidden, 1) for n in spec.side_layers})
            self.capture = nn.ModuleDict({n: nn.Linear(4 * spec.hidden, CAPTURE_LAYERS[n])
                                          for n in spec.capture_layers})
            self.jband = (nn.Linear(spec.hidden, len(spec.junction_bands))
                          if spec.junction_bands else None)
            self.gray = (nn.Linear(spec.hidden, 2 * spec.gap_rays - 1)
                         if spec.gap_rays else None)
            self.to(memory_format=torch.channels_last)
            n_fixed = len(self.tail._blocks) - spec.n_trainable
            self.fixed = list(self.tail._blocks)[:n_fixed]
            if spec.n_trainable == 0:  # heads only: the head convolution stays pretrained
                self.fixed += [self.tail._conv_head, self.tail._bn1]
            for m in self.fixed:
                for p in m.parameters():
                    p.requires_grad_(False)

        def train(self, mode: bool = True):
            super().train(mode)
            for m in self.fixed:
                m.eval()  # frozen batch-norm statistics
            return self

        @staticmethod
        def pool(f):
            """The head convolution's map pooled to its mean and the spec's grid."""
            g = torch.nn.functional.adaptive_avg_pool2d(f, tuple(spec.pool_grid)).flatten(1)
            return torch.cat([f.mean((2, 3)), g], 1)

        def pooled(self, h):
            return self.pool(self.tail.tail(h, 0))

        def forward(self, h):
            return self.from_pooled(self.pooled(h))

        @staticmethod
        def bit_input(e, first: int):
            """(n, 2, width): what the logits of crops ``first`` and ``first + 1`` (the F / B
            or the L / R pair) read from the (n, 4, hidden) crop embeddings. Without
            ``context`` each crop's own embedding. With it, the crop's own, the opposite
            crop's and the mean of the two crops across, so one function serves both crops
            of a pair and a mirrored or reversed capture gives the same inputs: a junction a
            few metres ahead lies below the front crop but at the edges of the side crops,
            and a side crop sees the streets a front crop runs into."""
            pair = e[:, first:first + 2]
            if not spec.context:
                return pair
            other = e[:, 2 - first:4 - first].mean(1, keepdim=True).expand(-1, 2, -1)
            return torch.cat([pair, pair.flip(1), other], 2)

        def from_pooled(self, pooled):
            """{head: logits}: ``bsd`` (n, 4) in FBLR order, side layers (n, 2) in LR order,
            capture layers (n, values), from the (4n, 6400) pooled crop features."""
            e = self.embed(pooled).reshape(-1, 4, spec.hidden)
            out = {"bsd": torch.cat([self.junc(self.bit_input(e, 0))[..., 0],
                                     self.gap(self.bit_input(e, 2))[..., 0]], 1)}
            for n, lin in self.side.items():
                out[n] = lin(e[:, 2:])[..., 0]
            flat = e.reshape(len(e), -1)
            for n, lin in self.capture.items():
                out[n] = lin(flat)
            if self.jband is not None and self.training:
                out["jband"] = self.jband(e[:, :2])  # (n, 2, bands)
            if self.gray is not None and self.training:
                out["gray"] = self.gray(e[:, 2:])  # (n, 2, rays + rays - 1)
            return out

    return Heads()


def trunk_activations(backbone: Any, crops: np.ndarray, start: int, batch: int = 128,
                      progress: Any | None = None) -> np.ndarray:
    """(N, C, h, w) float16 activations entering block ``start`` of N uint8 RGB crops."""
    torch = _torch()
    out = []
    with torch.inference_mode():
        for i in range(0, len(crops), batch):
            h = backbone.trunk(bb.normalise(crops[i:i + batch]), start)
            out.append(h.to(torch.float16).numpy())
            if progress is not None:
                progress.update(len(crops[i:i + batch]))
    return np.concatenate(out) if out else np.zeros((0, bb.block_channels(start), 1, 1),
                                                     np.float16)


# ---------------------------------------------------------------------------------------
# training
# ---------------------------------------------------------------------------------------

@dataclass
class Targets:
    """Labels of n captures: ``bsd`` (n, 4) 0/1 in FBLR order, side layers (n, 2) in LR
    order, capture layers (n,) values."""

    bsd: np.ndarray
    side: dict[str, np.ndarray] = field(default_factory=dict)
    capture: dict[str, np.ndarray] = field(default_factory=dict)
    #: (n, 2) metres to the nearest junction ahead / behind (inf: none within range); what
    #: the ``jband`` head learns
    junction_m: np.ndarray | None = None
    #: (n, 2, 2 r - 1) 0/1 per left / right crop: r "wall within 30 m" flags of the gap
    #: label's rays, then r - 1 "two buildings that do not touch" flags of neighbouring rays;
    #: what the ``gray`` head learns
    gap_rays: np.ndarray | None = None

    def take(self, idx: np.ndarray) -> Targets:
        return Targets(self.bsd[idx], {k: v[idx] for k, v in self.side.items()},
                       {k: v[idx] for k, v in self.capture.items()},
                       None if self.junction_m is None else self.junction_m[idx],
                       None if self.gap_rays is None else self.gap_rays[idx])

    def bands(self, edges: tuple[float, ...]) -> np.ndarray:
        """(n, 2, len(edges)) 0/1: the nearest junction ahead / behind within each edge."""
        if self.junction_m is None:
            raise ValueError("Targets.bands: no junction distances")
        return (self.junction_m[:, :, None] <= np.asarray(edges)[None, None, :]).astype(
            np.float32)


def binary_weights(y: np.ndarray) -> np.ndarray:
    """Per-sample weights giving each class half the total (balanced); columns separately."""
    y = np.asarray(y, np.float32)
    pos = np.clip(y.mean(0, keepdims=True), 1e-3, 1 - 1e-3)
    return np.where(y > 0.5, 0.5 / pos, 0.5 / (1 - pos)).astype(np.float32)


def _class_weights(y: np.ndarray, k: int) -> np.ndarray:
    c = np.bincount(np.asarray(y, np.int64), minlength=k).astype(np.float64)
    w = np.where(c > 0, c.sum() / (k * np.maximum(c, 1)), 0.0)
    return w.astype(np.float32)


def loss_terms(out: dict[str, Any], t: dict[str, Any], w: dict[str, Any]):
    """Sum of the heads' class-balanced losses (one term per head, each of weight 1)."""
    torch = _torch()
    F = torch.nn.functional
    total = F.binary_cross_entropy_with_logits(out["bsd"], t["bsd"], weight=w["bsd"])
    for k in t:
        if k == "bsd":
            continue
        if k in ("jband", "gray"):
            total = total + F.binary_cross_entropy_with_logits(out[k], t[k], weight=w[k])
        elif out[k].ndim == 2 and out[k].shape[1] == 2 and k in SIDE_LAYERS:
            total = total + F.binary_cross_entropy_with_logits(out[k], t[k], weight=w[k])
        else:
            total = total + F.cross_entropy(out[k], t[k], weight=w[k])
    return total


def _tensors(y: Targets, idx: np.ndarray, spec: HeadSpec):
    torch = _torch()
    t = {"bsd": torch.from_numpy(y.bsd[idx].astype(np.float32))}
    for n in spec.side_layers:
        t[n] = torch.from_numpy(y.side[n][idx].astype(np.float32))
    for n in spec.capture_layers:
        t[n] = torch.from_numpy(y.capture[n][idx].astype(np.int64))
    if spec.junction_bands:
        t["jband"] = torch.from_numpy(y.take(idx).bands(spec.junction_bands))
    if spec.gap_rays:
        t["gray"] = torch.from_numpy(y.gap_rays[idx].astype(np.float32))
    return t


def mirror_rays(g: np.ndarray, r: int) -> np.ndarray:
    """Gap-ray targets (..., 2 r - 1) of a crop seen mirrored: both ray orders reversed."""
    return np.concatenate([g[..., :r][..., ::-1], g[..., r:][..., ::-1]], -1)


def train_heads(acts: np.ndarray, y: Targets, spec: HeadSpec, backbone: Any, *, epochs: int,
                batch_captures: int, lr: float, weight_decay: float, seed: int,
                progress: Any | None = None, acts_flip: np.ndarray | None = None,
                score: Callable[[Any], float] | None = None, keep_best: bool = False):
    """Train the heads (and the backbone's tail) on n captures' cached trunk activations
    ``acts`` (4n, C, h, w); returns the model in eval mode, the per-epoch mean loss and the
    per-epoch ``score`` (empty without one).

    ``acts_flip``: the trunk's activations of the same crops mirrored left to right; each
    crop of a step is then drawn mirrored with probability 1/2 (every head's label is kept
    by the mirror: the bits and layers of a view do not depend on its handedness).
    ``score(model)``: called in eval mode after every epoch (e.g. a validation city's
    balanced accuracy); ``keep_best``: return the weights of the epoch with the highest
    score (the first on ties) instead of the last."""
    import copy

    torch = _torch()
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = build_heads(spec, backbone)
    n = len(y.bsd)
    wts: dict[str, Any] = {"bsd": torch.from_numpy(binary_weights(y.bsd))}
    for k in spec.side_layers:
        wts[k] = torch.from_numpy(binary_weights(y.side[k]))
    for k in spec.capture_layers:
        wts[k] = torch.from_numpy(_class_weights(y.capture[k], CAPTURE_LAYERS[k]))
    if spec.junction_bands:  # each band edge balanced on its own
        b = y.bands(spec.junction_bands)
        wts["jband"] = torch.from_numpy(binary_weights(b.reshape(n, -1)).reshape(b.shape))
    if spec.gap_rays:  # each ray flag balanced on its own, both sides pooled
        if y.gap_rays is None:
            raise ValueError("train_heads: the spec's gap-ray head needs Targets.gap_rays")
        g = y.gap_rays.astype(np.float32)
        wts["gray"] = torch.from_numpy(binary_weights(g.reshape(2 * n, -1)).reshape(g.shape))
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    steps = max(epochs * math.ceil(n / batch_captures), 1)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    a4 = acts.reshape(n, 4, *acts.shape[1:])
    if acts_flip is not None and acts_flip.shape != acts.shape:
        raise ValueError(f"train_heads: mirrored activations {acts_flip.shape} do not match "
                         f"the activations {acts.shape}")
    f4 = None if acts_flip is None else acts_flip.reshape(a4.shape)
    flips = np.random.default_rng([seed, 1])  # apart from torch's stream: no-flip runs as before
    hist: list[float] = []
    scores: list[float] = []
    best: tuple[float, dict[str, Any]] | None = None
    for _ in range(epochs):
        model.train()
        perm = torch.randperm(n, generator=gen).numpy()
        tot = 0.0
        for i in range(0, n, batch_captures):
            idx = np.sort(perm[i:i + batch_captures])
            if len(idx) < 2:
                continue
            xb = a4[idx]
            if f4 is not None:
                m = flips.random((len(idx), 4)) < 0.5
                xb = np.where(m[:, :, None, None, None], f4[idx], xb)
            h = torch.from_numpy(xb.reshape(-1, *acts.shape[1:]).astype(np.float32))
            out = model(h.contiguous(memory_format=torch.channels_last))
            t = _tensors(y, idx, spec)
            w = {k: (v[idx] if v.ndim >= 2 and len(v) == n else v) for k, v in wts.items()}
            if f4 is not None and spec.gap_rays:  # a mirrored side crop: its rays reversed
                side = m[:, 2:, None]
                t["gray"] = torch.from_numpy(np.where(
                    side, mirror_rays(t["gray"].numpy(), spec.gap_rays), t["gray"].numpy()))
                w["gray"] = torch.from_numpy(np.where(
                    side, mirror_rays(w["gray"].numpy(), spec.gap_rays), w["gray"].numpy()))
            loss = loss_terms(out, t, w)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach()) * len(idx)
            if progress is not None:
                progress.update(len(idx))
        hist.append(tot / n)
        if score is not None:
            model.eval()
            scores.append(float(score(model)))
            if keep_best and (best is None or scores[-1] > best[0]):
                best = (scores[-1], copy.deepcopy(model.state_dict()))
    if best is not None:
        model.load_state_dict(best[1])
    model.eval()
    return model, hist, scores


def predict_logits(model: Any, acts: np.ndarray, batch_captures: int = 64,
                   acts_flip: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Every head's logits for n captures' trunk activations (4n, C, h, w); with
    ``acts_flip`` (the activations of the crops mirrored left to right) the mean of the
    logits of the crops and of their mirror images."""
    if acts_flip is not None:
        a, b = predict_logits(model, acts, batch_captures), \
            predict_logits(model, acts_flip, batch_captures)
        return {k: 0.5 * (a[k] + b[k]) for k in a}
    torch = _torch()
    n = len(acts) // 4
    a4 = acts.reshape(n, 4, *acts.shape[1:])
    parts: dict[str, list[np.ndarray]] = {}
    with torch.inference_mode():
        for i in range(0, n, batch_captures):
            h = torch.from_numpy(a4[i:i + batch_captures].reshape(-1, *acts.shape[1:])
                                 .astype(np.float32))
            for k, v in model(h.contiguous(memory_format=torch.channels_last)).items():
                parts.setdefault(k, []).append(v.numpy())
    return {k: np.concatenate(v) for k, v in parts.items()}


# ---------------------------------------------------------------------------------------
# calibration and metrics
# ---------------------------------------------------------------------------------------

def _nll_binary(z: np.ndarray, y: np.ndarray, t: float) -> float:
    s = z / t
    return float(np.mean(np.logaddexp(0, s) - y * s))


def _nll_multi(z: np.ndarray, y: np.ndarray, t: float) -> float:
    s = z / t
    m = s.max(1, keepdims=True)
    lse = (m[:, 0] + np.log(np.exp(s - m).sum(1)))
    return float(np.mean(lse - s[np.arange(len(y)), y]))


def fit_temperature(z: np.ndarray, y: np.ndarray, multi: bool) -> float:
    """The temperature minimising the NLL of ``softmax(z / T)`` (or ``sigmoid``) on labels
    ``y``: golden-section search over ``log T`` in [-5, 5] (T from 0.007 to 148; the NLL is
    unimodal in T), widened while the minimum sits at an edge, and held within log T in
    [-12, 12] (separable labels drive T to 0, labels unrelated to the logits to infinity)."""
    z = np.asarray(z, np.float64)
    y = np.asarray(y)
    f = (lambda t: _nll_multi(z, y.astype(np.int64), t)) if multi else \
        (lambda t: _nll_binary(z.ravel(), y.ravel().astype(np.float64), t))
    lo, hi = -5.0, 5.0
    for _ in range(4):
        a, b = lo, hi
        g = (math.sqrt(5) - 1) / 2
        c, d = b - g * (b - a), a + g * (b - a)
        fc, fd = f(math.exp(c)), f(math.exp(d))
        for _ in range(80):
            if fc < fd:
                b, d, fd = d, c, fc
                c = b - g * (b - a)
                fc = f(math.exp(c))
            else:
                a, c, fc = c, d, fd
                d = a + g * (b - a)
                fd = f(math.exp(d))
        x = 0.5 * (a + b)
        if x < -12 or x > 12:  # separable labels (T -> 0) or no signal (T -> inf): stop
            break
        if x - lo < 0.01:
            lo, hi = lo - 10, lo + 0.5
        elif hi - x < 0.01:
            lo, hi = hi - 0.5, hi + 10
        else:
            return float(math.exp(x))
    return float(math.exp(min(max(x, -12.0), 12.0)))


def expected_calibration_error(p: np.ndarray, y: np.ndarray, bins: int = 15) -> float:
    """ECE of binary probabilities ``p`` against 0/1 labels: the bin-mass-weighted gap
    between mean confidence and accuracy, over ``bins`` equal-width confidence bins."""
    p = np.asarray(p, np.float64).ravel()
    y = np.asarray(y).ravel().astype(bool)
    conf = np.maximum(p, 1 - p)
    right = (p >= 0.5) == y
    idx = np.minimum(((conf - 0.5) * 2 * bins).astype(np.int64), bins - 1)
    ece = 0.0
    for b in range(bins):
        m = idx == b
        if m.any():
            ece += m.mean() * abs(conf[m].mean() - right[m].mean())
    return float(ece)


def balanced_accuracy(y: np.ndarray, pred: np.ndarray, k: int = 2) -> float:
    """Mean per-class recall over the classes present."""
    y = np.asarray(y).ravel().astype(np.int64)
    pred = np.asarray(pred).ravel().astype(np.int64)
    rec = [float(np.mean(pred[y == c] == c)) for c in range(k) if (y == c).any()]
    return float(np.mean(rec)) if rec else float("nan")


def sigmoid(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(z, np.float64)))  # no overflow


def softmax(z: np.ndarray) -> np.ndarray:
    z = np.asarray(z, np.float64)
    e = np.exp(z - z.max(1, keepdims=True))
    return e / e.sum(1, keepdims=True)


def head_report(logits: dict[str, np.ndarray], y: Targets, temps: dict[str, float]
                ) -> dict[str, Any]:
    """Per-head balanced accuracy, ECE (calibrated), and confusion at the decision rule."""
    rep: dict[str, Any] = {}
    zb = logits["bsd"]
    pb = sigmoid(zb / temps.get("bsd", 1.0))
    for i, v in enumerate("FBLR"):
        yy = y.bsd[:, i]
        pred = (zb[:, i] >= 0).astype(np.int64)
        rep[v] = _binary_entry(yy, pred, pb[:, i])
    for name, key in (("junc", slice(0, 2)), ("gap", slice(2, 4))):
        yy = y.bsd[:, key].ravel()
        pred = (zb[:, key] >= 0).astype(np.int64).ravel()
        rep[name] = _binary_entry(yy, pred, pb[:, key].ravel())
    for n, yy in y.side.items():
        z = logits[n]
        rep[n] = _binary_entry(yy.ravel(), (z >= 0).astype(np.int64).ravel(),
                               sigmoid(z / temps.get(n, 1.0)).ravel())
    for n, yy in y.capture.items():
        z = logits[n]
        k = CAPTURE_LAYERS[n]
        pred = z.argmax(1)
        p = softmax(z / temps.get(n, 1.0))
        conf = np.zeros((k, k), np.int64)
        np.add.at(conf, (yy.astype(np.int64), pred), 1)
        top = p.max(1)
        rep[n] = {"n": int(len(yy)), "balanced_accuracy": round(balanced_accuracy(yy, pred, k), 4),
                  "accuracy": round(float(np.mean(pred == yy)), 4),
                  "ece": round(_multi_ece(top, pred == yy), 4),
                  "class_share": [round(float(np.mean(yy == c)), 4) for c in range(k)],
                  "confusion": conf.tolist()}
    return rep


def _multi_ece(conf: np.ndarray, right: np.ndarray, bins: int = 15) -> float:
    idx = np.minimum((conf * bins).astype(np.int64), bins - 1)
    return float(sum((idx == b).mean() * abs(conf[idx == b].mean() - right[idx == b].mean())
                     for b in range(bins) if (idx == b).any()))


def _binary_entry(y: np.ndarray, pred: np.ndarray, p: np.ndarray) -> dict[str, Any]:
    y = y.astype(np.int64)
    tp = int(((y == 1) & (pred == 1)).sum())
    tn = int(((y == 0) & (pred == 0)).sum())
    fp = int(((y == 0) & (pred == 1)).sum())
    fn = int(((y == 1) & (pred == 0)).sum())
    return {"n": int(len(y)), "positives": int(y.sum()),
            "balanced_accuracy": round(balanced_accuracy(y, pred), 4),
            "accuracy": round(float(np.mean(pred == y)), 4) if len(y) else float("nan"),
            "ece": round(expected_calibration_error(p, y), 4),
            "p_est1_true0": round(fp / max(fp + tn, 1), 4),
            "p_est0_true1": round(fn / max(fn + tp, 1), 4),
            "tp": tp, "tn": tn, "fp": fp, "fn": fn}


def fit_temperatures(logits: dict[str, np.ndarray], y: Targets) -> dict[str, float]:
    """One temperature per head on the validation captures."""
    temps = {"bsd": fit_temperature(logits["bsd"], y.bsd, multi=False)}
    for n, yy in y.side.items():
        temps[n] = fit_temperature(logits[n], yy, multi=False)
    for n, yy in y.capture.items():
        temps[n] = fit_temperature(logits[n], yy, multi=True)
    return {k: float(f"{v:.5g}") for k, v in temps.items()}
