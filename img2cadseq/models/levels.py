"""What each VQ-VAE level reads and predicts, and how raw feature rows map to network
inputs and back (`FeatureCodec`).

A raw row (`encoding.hierarchy`) mixes continuous parameters and one-hot indicators:

- EB (10): 7 continuous [n_x, n_y, n_z, o_x, o_y, o_z, h] + the boolean one-hot
  (New, Join, Cut), read as 4 classes: the all-zero one-hot is Intersect.
- SP (4): 4 continuous [S_m, x_0, y_0, theta_0].
- CC (8): 5 continuous [l, dtheta, kappa, dx, dy] + the type one-hot (Line, Arc/Circle,
  EOS), 3 classes.

Continuous columns are standardised with the training set's mean and std. The CC level
is first mapped into a scale-free form (`transform="curve"`), because curve sizes span
two orders of magnitude (fillets and holes of radius 0.01 beside 1.5-long edges) and an
absolute error that is nothing on a long edge turns a small arc inside out:

    [l, dtheta, kappa, dx, dy] -> [asinh(l / 0.01), dtheta, asinh(kappa), cos phi, sin phi]

with phi = atan2(dy, dx) the chord's direction in the curve's frame (half the sweep of
an arc, 0 for a line). asinh keeps a roughly uniform relative precision on lengths and
radii; (cos phi, sin phi) carries the sweep independently of the size. Back in raw
units (dx, dy) = l * (cos phi, sin phi) / |(cos phi, sin phi)|.

The ablation's flat encoding (`encoding.flat`) has its own specs, `LEVELS["<level>_flat"]`
(`level_spec(level, "flat")`), with the same shapes so the same networks read them:
EB and SP are the hierarchical specs (the SP row's column 0 is a size term there, not
S_m); CC (8) is [x, y, x_m, y_m, sweep] + the same type one-hot, absolute coordinates
standardised directly (no "curve" transform). Its sweep is not an angle column: it is
not periodic (a circle's 2*pi is not an arc's 0). A codec's state names its level and
encoding, so `FeatureCodec.from_state_dict` restores either.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from img2cadseq.encoding.flat import check_encoding
from img2cadseq.encoding.hierarchy import CC_DIM, EB_DIM, SP_DIM


def spec_key(level: str, encoding: str) -> str:
    """A spec's key in LEVELS: the level name, with "_<encoding>" for the non-default encodings."""
    return level if encoding == "hierarchical" else f"{level}_{encoding}"


@dataclass(frozen=True)
class LevelSpec:
    name: str
    raw_dim: int
    continuous: tuple[int, ...]          # raw columns predicted by regression
    onehot: tuple[int, ...]              # raw columns of the categorical one-hot (may be empty)
    n_classes: int                       # classes of the categorical head (0 when none)
    transform: str = "none"              # "curve": the CC level's scale-free form (module docstring)
    group_ids: bool = False              # rows carry a group index (SP: the block of each loop)
    angles: tuple[int, ...] = ()         # raw columns that are angles (compared on the circle)
    encoding: str = "hierarchical"       # which row encoding the level reads (`encoding.flat.ENCODINGS`)
    # each continuous column's quantisation range in raw units, for DeepCAD's accuracy
    # (`FeatureCodec.tolerance`): lengths and positions span the normalised box [-1, 1],
    # angles a turn, sweeps two
    ranges: tuple[float, ...] = ()
    curvature: int | None = None         # the column judged by the curve's deviation (`within_tolerance`)

    @property
    def key(self) -> str:
        return spec_key(self.name, self.encoding)

    @property
    def input_dim(self) -> int:
        return len(self.continuous) + self.n_classes

    def classes(self, rows: np.ndarray) -> np.ndarray:
        """(N, raw_dim) -> (N,) class index; an all-zero EB one-hot is the extra class."""
        if not self.n_classes:
            return np.zeros(len(rows), np.int64)
        oh = rows[:, list(self.onehot)]
        cls = oh.argmax(1)
        if self.n_classes > len(self.onehot):
            cls = np.where(oh.max(1) < 0.5, len(self.onehot), cls)
        return cls.astype(np.int64)


_BOX, _TURN = 2.0, 2 * np.pi
_HIERARCHICAL = (
    LevelSpec("eb", EB_DIM, (0, 1, 2, 3, 4, 5, 6), (7, 8, 9), 4, ranges=(_BOX,) * 7),
    LevelSpec("sp", SP_DIM, (0, 1, 2, 3), (), 0, group_ids=True, angles=(3,), ranges=(_BOX, _BOX, _BOX, _TURN)),
    LevelSpec("cc", CC_DIM, (0, 1, 2, 3, 4), (5, 6, 7), 3, transform="curve", angles=(1,),
              ranges=(_BOX, _TURN, _BOX, _BOX, _BOX), curvature=2),
)
_FLAT = (
    replace(_HIERARCHICAL[0], encoding="flat"),
    replace(_HIERARCHICAL[1], encoding="flat"),
    LevelSpec("cc", CC_DIM, (0, 1, 2, 3, 4), (5, 6, 7), 3, encoding="flat", ranges=(_BOX,) * 4 + (2 * _TURN,)),
)
LEVELS: dict[str, LevelSpec] = {spec.key: spec for spec in (*_HIERARCHICAL, *_FLAT)}
CC_EOS_CLASS = 2
CC_ARC_CLASS = 1
LENGTH_SCALE = 0.01  # normalised units: lengths well above it are compared relatively
# standardised values are clipped to +-this many standard deviations: a real part's "through
# all" cut 300 units deep (the part spans 1.5) would otherwise dominate every loss
STANDARD_CLIP = 8.0


def level_spec(level: str, encoding: str = "hierarchical") -> LevelSpec:
    """The spec of level "eb" | "sp" | "cc" under an encoding ("hierarchical" | "flat")."""
    key = spec_key(level, check_encoding(encoding))
    if key not in LEVELS:
        raise ValueError(f"unknown level {level!r}; known: eb, sp, cc")
    return LEVELS[key]


def _to_net(spec: LevelSpec, cont, xp):
    """Raw continuous columns (..., n) -> the network's form (numpy or torch as xp)."""
    if spec.transform != "curve":
        return cont
    l, dtheta, kappa, dx, dy = (cont[..., j] for j in range(5))
    phi = xp.arctan2(dy, dx)
    return xp.stack([xp.arcsinh(l / LENGTH_SCALE), dtheta, xp.arcsinh(kappa), xp.cos(phi), xp.sin(phi)], -1)


def _to_raw(spec: LevelSpec, net, xp):
    if spec.transform != "curve":
        return net
    a_l, dtheta, a_k, c, s = (net[..., j] for j in range(5))
    l = xp.sinh(a_l) * LENGTH_SCALE
    norm = xp.sqrt(c * c + s * s + 1e-12)
    return xp.stack([l, dtheta, xp.sinh(a_k), l * c / norm, l * s / norm], -1)


class FeatureCodec:
    """Raw rows <-> (standardised continuous values, class index) for one level."""

    def __init__(self, spec: LevelSpec, mean: np.ndarray, std: np.ndarray, lo: np.ndarray, hi: np.ndarray):
        self.spec = spec
        self.mean, self.std = np.asarray(mean, np.float64), np.asarray(std, np.float64)
        self.lo, self.hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)  # raw range, for tolerances

    @classmethod
    def fit(cls, spec: LevelSpec, rows: np.ndarray) -> "FeatureCodec":
        """Statistics of the continuous columns over (N, raw_dim) training rows."""
        rows = np.asarray(rows, np.float64)
        x = cls._forward_transform(spec, rows[:, list(spec.continuous)])
        # robust to a few far-out values (a real "through all" cut 300 units deep): the
        # statistics of the values clipped to their 0.5-99.5 percentiles
        lo, hi = np.percentile(x, [0.5, 99.5], axis=0) if len(x) else (0.0, 0.0)
        x = np.clip(x, lo, hi)
        std = x.std(0)
        raw = rows[:, list(spec.continuous)]
        return cls(spec, x.mean(0), np.where(std > 1e-8, std, 1.0), raw.min(0), raw.max(0))

    @staticmethod
    def _forward_transform(spec: LevelSpec, cont: np.ndarray) -> np.ndarray:
        return _to_net(spec, np.asarray(cont, np.float64), np)

    def encode(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, raw_dim) -> continuous (N, n_cont) float32, classes (N,) int64."""
        rows = np.asarray(rows, np.float64).reshape(-1, self.spec.raw_dim)
        x = self._forward_transform(self.spec, rows[:, list(self.spec.continuous)])
        z = np.clip((x - self.mean) / self.std, -STANDARD_CLIP, STANDARD_CLIP)
        return z.astype(np.float32), self.spec.classes(rows)

    def to_raw_continuous(self, x):
        """Standardised (..., n_cont) -> raw units; numpy or torch (differentiable)."""
        if isinstance(x, torch.Tensor):
            net = x * torch.as_tensor(self.std, dtype=x.dtype, device=x.device) + \
                torch.as_tensor(self.mean, dtype=x.dtype, device=x.device)
            return _to_raw(self.spec, net, torch)
        return _to_raw(self.spec, np.asarray(x, np.float64) * self.std + self.mean, np)

    def decode(self, cont: np.ndarray, classes: np.ndarray) -> np.ndarray:
        """Standardised continuous (N, n_cont) + classes (N,) -> raw rows (N, raw_dim)."""
        n = len(classes)
        rows = np.zeros((n, self.spec.raw_dim))
        rows[:, list(self.spec.continuous)] = self.to_raw_continuous(np.asarray(cont).reshape(n, -1))
        for k, col in enumerate(self.spec.onehot):
            rows[:, col] = (np.asarray(classes) == k)
        return rows

    def periods(self) -> np.ndarray:
        """(n_cont,) each continuous column's period in standardised units: 2*pi / std for
        the angle columns (which no transform changes), 0 for the others."""
        out = np.zeros(len(self.spec.continuous))
        for c in self.spec.angles:
            j = self.spec.continuous.index(c)
            out[j] = 2 * np.pi / self.std[j]
        return out

    def within_tolerance(self, pred: np.ndarray, true: np.ndarray) -> np.ndarray:
        """Standardised (..., n_cont) predictions and truths -> (..., n_cont) bool: DeepCAD's
        test, each parameter within `tolerance()` of the truth in raw units (angles on the
        circle).

        A curvature has no quantisation range of its own (a line's is 0, a 0.5 mm fillet's
        thousands): it counts as right when the curve it draws stays within the length
        tolerance of the true one, i.e. when the sagitta over the true chord changes by
        less than it (|dkappa| l^2 / 8), or, for a full circle (chord 0), the radius does."""
        pred, true = self.to_raw_continuous(pred), self.to_raw_continuous(true)
        diff = np.abs(pred - true)
        for c in self.spec.angles:
            j = self.spec.continuous.index(c)
            diff[..., j] = np.abs(np.pi - np.mod(np.pi - (pred[..., j] - true[..., j]), 2 * np.pi))
        if self.spec.curvature is not None:
            k = self.spec.continuous.index(self.spec.curvature)
            chord = np.abs(true[..., 0])
            with np.errstate(divide="ignore", invalid="ignore"):
                radius = np.abs(1 / np.abs(pred[..., k]) - 1 / np.abs(true[..., k]))
            diff[..., k] = np.where(chord > 1e-9, diff[..., k] * chord ** 2 / 8, np.nan_to_num(radius, nan=0.0))
        return diff <= self.tolerance()

    def tolerance(self, levels: int = 256, eta: float = 3.0) -> np.ndarray:
        """DeepCAD's tolerance per continuous column: eta quantisation steps of the column's
        range (`LevelSpec.ranges`, fixed, so that accuracies of runs trained on other data
        compare) split into `levels` levels, in raw units; the training range for specs
        without ranges."""
        span = np.asarray(self.spec.ranges, np.float64) if self.spec.ranges else self.hi - self.lo
        return eta * span / levels

    def state_dict(self) -> dict:
        return {"level": self.spec.name, "encoding": self.spec.encoding, "mean": self.mean.tolist(),
                "std": self.std.tolist(), "lo": self.lo.tolist(), "hi": self.hi.tolist()}

    @classmethod
    def from_state_dict(cls, state: dict) -> "FeatureCodec":
        """Also reads states written before codecs recorded their encoding (hierarchical)."""
        spec = level_spec(state["level"], state.get("encoding", "hierarchical"))
        return cls(spec, state["mean"], state["std"], state["lo"], state["hi"])
