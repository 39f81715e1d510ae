"""Interpretability metrics of the DTCP paper (§4 "Interpretability", Tables 3 and 4, supplementary concept
table): EigenCam saliency, Shared Interest (IoU, GTC, SC) against ground-truth masks, concept IoU, and the
saliency–steering Pearson correlation compared between agents with Fisher's z.

Pure functions over numpy arrays and a tidy per-frame table; imports neither torch nor gymnasium. The driver
that collects the frames is :mod:`dtcp_bench.evaluate.interpret_run`. Every choice the paper leaves open is
written down in :data:`DEFINITIONS` (copied into ``interpret.json``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
import pandas as pd
from scipy import stats as sps

from dtcp_bench.errors import ConfigError
from dtcp_bench.report.stats import _percentile
from dtcp_bench.types import LIGHT_INSTANCE_BASE, LIGHT_LINE_INSTANCE_BASE, SemanticClass

# ------------------------------------------------------------------------------------------------------------
# Configuration and definitions
# ------------------------------------------------------------------------------------------------------------

# Infraction-related categories of Table 3 and the semantic classes whose pixels form each one
CATEGORY_CLASSES: dict[str, tuple[SemanticClass, ...]] = {
    "pedestrians": (SemanticClass.PEDESTRIAN,),
    "cyclists": (SemanticClass.CYCLIST,),
    "vehicles": (SemanticClass.VEHICLE,),
    "traffic_lights": (SemanticClass.LIGHT_RED, SemanticClass.LIGHT_YELLOW, SemanticClass.LIGHT_GREEN),
}
OVERALL = "overall"  # the union of the categories' masks in a frame
CATEGORIES: tuple[str, ...] = (*CATEGORY_CLASSES, OVERALL)
# Driving concepts of the supplementary table: exact semantic pixels (a concept has no instances to box)
CONCEPT_CLASSES: dict[str, SemanticClass] = {
    "road": SemanticClass.ROAD,
    "roadline": SemanticClass.ROADLINE,
    "sidewalk": SemanticClass.SIDEWALK,
}
METRICS = ("iou", "gtc", "sc")
METRIC_LABELS = {"iou": "IoU", "gtc": "GTC", "sc": "SC"}
STATISTICS = ("lateral_centroid", "left_right_balance", "mass")
SIGNALS = ("steer_ctrl", "steer_traj")
MIN_PAIRS = 4  # Fisher's z needs n - 3 > 0; fewer pairs give no correlation at all

MaskMode = Literal["box", "pixels"]
Statistic = Literal["lateral_centroid", "left_right_balance", "mass"]
EigenCamVariant = Literal["grad_cam", "uncentred"]
Binarise = Literal["mean_std", "max_fraction"]
LightTruth = Literal["signal", "signal_and_line"]
EIGENCAM_VARIANTS: tuple[str, ...] = ("grad_cam", "uncentred")
BINARISE_MODES: tuple[str, ...] = ("mean_std", "max_fraction")
LIGHT_TRUTHS: tuple[str, ...] = ("signal", "signal_and_line")
GRAD_CAM_EPS = 1e-7  # pytorch-grad-cam's scale_cam_image: (x - min) / (1e-7 + max(x - min))


@dataclass(frozen=True)
class InterpretConfig:
    """How saliency maps become masks and statistics (every field is written into ``interpret.json``).

    The defaults follow the reference tools: EigenCAM as pytorch-grad-cam 1.5.7 computes it, Shared
    Interest's binarisation (mean + 1 std after min-max normalisation), signal heads without their stop
    line, and the saliency mass for Table 4. The earlier choices stay selectable by name."""

    # "grad_cam": pytorch-grad-cam's EigenCAM (channels centred, first principal component, no sign rule,
    # ReLU, min-max); "uncentred": raw activations, sign fixed by the loadings' sum, divided by the max
    eigencam: EigenCamVariant = "grad_cam"
    # "mean_std": Shared Interest's binarize_std (salient when >= mean + num_std x std of the min-max
    # normalised map); "max_fraction": >= threshold x the map's own maximum (and > 0)
    binarise: Binarise = "mean_std"
    num_std: float = 1.0  # [std] for binarise="mean_std"
    threshold: float = 0.5  # [-] fraction of the maximum, for binarise="max_fraction"
    # ground truth of the object categories: "box" = each instance's axis-aligned bounding box in the image
    # (the paper's masks), "pixels" = the renderer's exact pixels
    gt_mask: MaskMode = "box"
    # traffic_lights: "signal" = the signal heads (the paper boxes the signal), "signal_and_line" = head and
    # the stop line painted in its colour, boxed together
    light_truth: LightTruth = "signal"
    # the per-frame saliency scalar of Table 4 shown first (all of STATISTICS are computed and stored)
    statistic: Statistic = "mass"

    def __post_init__(self) -> None:
        if self.eigencam not in EIGENCAM_VARIANTS:
            raise ConfigError(None, "eigencam", f"one of {list(EIGENCAM_VARIANTS)}", self.eigencam)
        if self.binarise not in BINARISE_MODES:
            raise ConfigError(None, "binarise", f"one of {list(BINARISE_MODES)}", self.binarise)
        if not (isinstance(self.num_std, (int, float)) and 0.0 <= float(self.num_std) <= 3.0):
            raise ConfigError(None, "num_std", "standard deviations in [0, 3]", self.num_std)
        if not (isinstance(self.threshold, (int, float)) and 0.0 <= float(self.threshold) <= 1.0):
            raise ConfigError(None, "threshold", "a fraction of the map's maximum in [0, 1]", self.threshold)
        if self.gt_mask not in ("box", "pixels"):
            raise ConfigError(None, "gt_mask", "'box' or 'pixels'", self.gt_mask)
        if self.light_truth not in LIGHT_TRUTHS:
            raise ConfigError(None, "light_truth", f"one of {list(LIGHT_TRUTHS)}", self.light_truth)
        if self.statistic not in STATISTICS:
            raise ConfigError(None, "statistic", f"one of {list(STATISTICS)}", self.statistic)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def phrases(self) -> dict[str, str]:
        """The saliency map, the mask and the traffic-light truth in words (tables and reports print them)."""
        cam = {
            "grad_cam": "EigenCAM as pytorch-grad-cam 1.5.7 computes it",
            "uncentred": "uncentred EigenCam",
        }
        if self.binarise == "mean_std":
            mask = f"salient pixels >= mean + {self.num_std:g} std of the min-max map (Shared Interest)"
        else:
            mask = f"salient pixels >= {self.threshold:g} x the map's maximum"
        lights = "signal heads" if self.light_truth == "signal" else "signal heads with their stop lines"
        return {"cam": cam[self.eigencam], "mask": mask, "lights": lights}

    def describe(self) -> str:
        """One line naming the definitions behind the tables (the report prints it beside them)."""
        p = self.phrases()
        return (
            f"{p['cam']}; {p['mask']}; ground truth: {self.gt_mask}, traffic lights = {p['lights']}; "
            f"Table 4 statistic first: {self.statistic}"
        )


DEFINITIONS: dict[str, str] = {
    "eigencam": (
        "Layer-4 feature map (C, h, w) as an (h*w, C) matrix X. eigencam=grad_cam (default) is "
        "pytorch-grad-cam 1.5.7's EigenCAM (utils/svd_on_activations.py get_2d_projection, then "
        "BaseCAM.compute_cam_per_layer and aggregate_multi_layers): X in float32 with each channel's "
        "spatial mean subtracted, p = X v1 on the first right singular vector of numpy's SVD (its sign as "
        "LAPACK returns it: no sign rule), ReLU, then (p - min) / (1e-7 + max(p - min)); after the bilinear "
        "upsampling, ReLU and the same min-max again. eigencam=uncentred: X NOT mean-centred (the EigenCAM "
        "paper, Muhammad & Yeasin 2020: the class-relevant direction is the first principal component of "
        "the raw activations), projection p = X v1. Sign: v1 is oriented so that p has a positive inner "
        "product with the channel-mean map X 1/C (equivalently sum(v1) > 0, since <Xv1, X1> = s1^2 <v1, 1>); "
        "ties go to the largest-magnitude loading being positive. Then ReLU and division by the maximum (an "
        "all-zero map stays zero). For non-negative (post-ReLU) maps v1 >= 0, so p >= 0 and the ReLU is "
        "a no-op: the map follows where the dominant channel pattern is active."
    ),
    "upsample": (
        "Bilinear to the image size with half-pixel centres and clamped edges (cv2.resize INTER_LINEAR, "
        "torch interpolate align_corners=False, as pytorch-grad-cam resizes its maps)."
    ),
    "saliency_mask": (
        "binarise=mean_std (default, Shared Interest's util.binarize_std): m = (cam_up - min) / (max - min), "
        "S = {m >= mean(m) + num_std * std(m)} (population std; a constant map has an empty S). "
        "binarise=max_fraction: S = {pixels: cam_up > 0 and cam_up >= threshold * max(cam_up)}."
    ),
    "ground_truth": (
        "From the renderer's exact semantic and instance maps. pedestrians = PEDESTRIAN, cyclists = CYCLIST, "
        "vehicles = VEHICLE (not the ego, not static obstacles), traffic_lights = LIGHT_RED|YELLOW|GREEN "
        "pixels of the signal heads (light_truth=signal, default: the paper boxes the signal), or of the "
        "heads and the stop lines painted in their colour, each light's head and line boxed together "
        "(light_truth=signal_and_line). gt_mask=box: each (instance, class) pixel "
        "set is replaced by its filled axis-aligned bounding box in the image, as the paper's masks are "
        "made from bounding boxes; gt_mask=pixels: the exact pixels. overall = the union of the four "
        "categories' masks. Concepts road, roadline, sidewalk are the exact semantic pixels of ROAD, "
        "ROADLINE, SIDEWALK (crosswalks and stop markings are their own classes)."
    ),
    "shared_interest": (
        "Boggust et al. 2022: IoU = |S∩G|/|S∪G|, GTC = |S∩G|/|G|, SC = |S∩G|/|S|. A frame whose G is empty "
        "for a category is skipped for that category (all three undefined); a frame with non-empty G and an "
        "empty S has IoU = GTC = 0 and an undefined SC, skipped for SC only. Aggregates are means over the "
        "frames that define the metric (n_frames, n_sc); per category, overall and per town."
    ),
    "concept_iou": "IoU of S with each concept's pixels; frames without the concept skipped; mean of frames.",
    "lateral_centroid": (
        "A signed alternative to Table 4's 'saliency mass': the horizontal centre of mass of the upsampled "
        "EigenCam, sum(cam * x) / sum(cam), with x the pixel column's offset from the image centre divided "
        "by half the width (-1 = left edge, +1 = right edge). The camera is ego-centred and heading-up, so "
        "x > 0 is to the ego's right, the direction of positive steer. Undefined for an all-zero map. The "
        "paper says only 'saliency mass'/'saliency magnitude'; a signed lateral statistic is what can "
        "correlate with a signed steer."
    ),
    "left_right_balance": (
        "(R - L) / (R + L), R and L the EigenCam mass right and left of the centre column (the centre column "
        "of an odd width counts for neither). Undefined for an all-zero map."
    ),
    "mass": (
        "Table 4's default statistic, the paper's 'saliency mass'/'saliency magnitude': the mean of the "
        "upsampled EigenCam over the image (unsigned)."
    ),
    "correlation": (
        "Pearson r (scipy.stats.pearsonr) between a saliency statistic and the agent's own steer over the "
        "sampled frames with both finite: steer_ctrl = the control branch's decoded steer, steer_traj = the "
        "trajectory branch's PID steer. Undefined (NaN, with a reason) with fewer than 4 pairs or a constant "
        "series."
    ),
    "fisher_z": (
        "Each agent against the first (the baseline): z = (atanh r_agent - atanh r_baseline) / "
        "sqrt(1/(n_agent-3) + 1/(n_baseline-3)), two-sided p = 2 * (1 - Phi(|z|)); R2 = r_agent^2 / "
        "r_baseline^2 (the paper's relative explained variance). The test assumes independent samples: "
        "with interpret's default driver=own each agent is scored on the frames of its own runs (as the "
        "paper scores each agent on its own driving); with a shared driver both are scored on the same "
        "frames, which breaks that. Consecutive frames of a route are correlated either way, so p is "
        "optimistic; it is the paper's statistic, reported as such."
    ),
}


# ------------------------------------------------------------------------------------------------------------
# EigenCam
# ------------------------------------------------------------------------------------------------------------

SIGN_TIE_TOLERANCE = 1e-12  # |sum(v1)| below this x sum(|v1|) is a tie of the sign rule


def eigencam(feature_map: np.ndarray, variant: EigenCamVariant = "grad_cam") -> np.ndarray:
    """EigenCam of a (C, h, w) feature map as an (h, w) map in [0, 1] (see ``DEFINITIONS["eigencam"]``)."""
    f = np.asarray(feature_map)
    if f.ndim != 3:
        raise ValueError(f"feature map must be (C, h, w); got shape {f.shape}")
    if not np.all(np.isfinite(f)):
        raise ValueError("feature map has non-finite values")
    if variant not in EIGENCAM_VARIANTS:
        raise ValueError(f"eigencam variant must be one of {list(EIGENCAM_VARIANTS)}; got {variant!r}")
    c, h, w = f.shape
    if variant == "grad_cam":
        return _grad_cam_projection(f.astype(np.float32).reshape(c, h * w).T).reshape(h, w)
    x = f.astype(np.float64).reshape(c, h * w).T  # (positions, channels)
    if not np.any(x):
        return np.zeros((h, w))
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    v = vt[0]
    total = float(v.sum())
    if abs(total) > SIGN_TIE_TOLERANCE * float(np.abs(v).sum()):
        flip = total < 0
    else:
        flip = bool(v[int(np.argmax(np.abs(v)))] < 0)
    if flip:
        v = -v
    cam = np.maximum(x @ v, 0.0).reshape(h, w)
    peak = float(cam.max())
    return cam / peak if peak > 0 else cam


def _grad_cam_projection(x: np.ndarray) -> np.ndarray:
    """pytorch-grad-cam's projection of a float32 (positions, channels) matrix, then ReLU and min-max."""
    x = x - x.mean(axis=0)
    _, _, vt = np.linalg.svd(x, full_matrices=True)
    return _min_max(np.maximum((x @ vt[0]).astype(np.float32), 0.0))


def _min_max(a: np.ndarray) -> np.ndarray:
    """(a - min) / (1e-7 + max(a - min)), as pytorch-grad-cam's ``scale_cam_image``."""
    a = np.asarray(a, dtype=np.float64)
    a = a - a.min()
    return a / (GRAD_CAM_EPS + a.max())


def saliency_map(cam: np.ndarray, size: tuple[int, int], variant: EigenCamVariant = "grad_cam") -> np.ndarray:
    """An (h, w) EigenCam upsampled to the image ``size`` (H, W); for ``grad_cam``, ReLU and min-max
    again after the resize (pytorch-grad-cam's ``aggregate_multi_layers`` of one layer)."""
    up = upsample(cam, size)
    return _min_max(np.maximum(up, 0.0)) if variant == "grad_cam" else up


def _linear_weights(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source indices (i0, i1) and weights of i1 for half-pixel-centre linear resampling."""
    src = (np.arange(n_out, dtype=np.float64) + 0.5) * (n_in / n_out) - 0.5
    src = np.clip(src, 0.0, n_in - 1)
    i0 = np.floor(src).astype(np.intp)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, src - i0


def upsample(cam: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of an (h, w) map to ``size`` = (H, W), half-pixel centres, edges clamped.

    Written as ``a + t * (b - a)`` so a constant map stays exactly constant.
    """
    a = np.asarray(cam, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"map must be (h, w); got shape {a.shape}")
    height, width = (int(s) for s in size)
    if height < 1 or width < 1:
        raise ValueError(f"size must be positive; got {size}")
    r0, r1, tr = _linear_weights(a.shape[0], height)
    rows = a[r0] + tr[:, None] * (a[r1] - a[r0])  # (H, w)
    c0, c1, tc = _linear_weights(a.shape[1], width)
    return rows[:, c0] + tc[None, :] * (rows[:, c1] - rows[:, c0])


def binarise_max_fraction(cam_up: np.ndarray, threshold: float) -> np.ndarray:
    """Binary saliency set S: pixels > 0 and >= ``threshold`` x the map's maximum (empty for a zero map)."""
    m = np.asarray(cam_up, dtype=np.float64)
    peak = float(m.max()) if m.size else 0.0
    if peak <= 0:
        return np.zeros(m.shape, dtype=bool)
    return (m > 0) & (m >= float(threshold) * peak)


def binarise_std(cam_up: np.ndarray, num_std: float = 1.0) -> np.ndarray:
    """Shared Interest's ``binarize_std``: min-max normalise, salient where >= mean + num_std x std
    (population std). A constant map (max = min) has no salient pixel."""
    m = np.asarray(cam_up, dtype=np.float64)
    if not m.size:
        return np.zeros(m.shape, dtype=bool)
    lo, hi = float(m.min()), float(m.max())
    if hi <= lo:
        return np.zeros(m.shape, dtype=bool)
    n = (m - lo) / (hi - lo)
    return n >= float(n.mean()) + float(num_std) * float(n.std())


def saliency_mask(cam_up: np.ndarray, config: InterpretConfig) -> np.ndarray:
    """The saliency set S of an upsampled map under ``config.binarise`` (``DEFINITIONS["saliency_mask"]``)."""
    if config.binarise == "mean_std":
        return binarise_std(cam_up, config.num_std)
    return binarise_max_fraction(cam_up, config.threshold)


# ------------------------------------------------------------------------------------------------------------
# Ground truth
# ------------------------------------------------------------------------------------------------------------


def boxes_of(pixels: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """Each instance's pixels in ``pixels`` replaced by its filled axis-aligned bounding box."""
    out = np.zeros(pixels.shape, dtype=bool)
    ids = instance[pixels]
    for k in np.unique(ids):
        rows, cols = np.nonzero(pixels & (instance == k))
        out[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1] = True
    return out


def category_masks(
    semantic: np.ndarray, instance: np.ndarray, mode: MaskMode = "box", lights: LightTruth = "signal"
) -> dict[str, np.ndarray]:
    """Ground-truth masks of the Table 3 categories and their union ``overall``. ``lights``: the traffic
    lights' signal heads only, or heads and stop lines (each line boxed with its head)."""
    semantic = np.asarray(semantic)
    instance = np.asarray(instance)
    if semantic.shape != instance.shape or semantic.ndim != 2:
        raise ValueError(f"semantic {semantic.shape} and instance {instance.shape} must be the same (H, W)")
    if lights not in LIGHT_TRUTHS:
        raise ValueError(f"lights must be one of {list(LIGHT_TRUTHS)}; got {lights!r}")
    line = instance >= LIGHT_LINE_INSTANCE_BASE
    if lights == "signal_and_line":  # a line takes its head's id, so the two are one instance
        instance = np.where(line, instance - LIGHT_LINE_INSTANCE_BASE + LIGHT_INSTANCE_BASE, instance)
    masks: dict[str, np.ndarray] = {}
    for name, classes in CATEGORY_CLASSES.items():
        mask = np.zeros(semantic.shape, dtype=bool)
        for cls in classes:  # boxes per (instance, class)
            pixels = semantic == int(cls)
            if name == "traffic_lights" and lights == "signal":
                pixels &= ~line
            if pixels.any():
                mask |= boxes_of(pixels, instance) if mode == "box" else pixels
        masks[name] = mask
    masks[OVERALL] = np.logical_or.reduce([masks[name] for name in CATEGORY_CLASSES])
    return masks


def concept_masks(semantic: np.ndarray) -> dict[str, np.ndarray]:
    """Exact pixel masks of the driving concepts (road, roadline, sidewalk)."""
    semantic = np.asarray(semantic)
    return {name: semantic == int(cls) for name, cls in CONCEPT_CLASSES.items()}


# ------------------------------------------------------------------------------------------------------------
# Shared Interest
# ------------------------------------------------------------------------------------------------------------


class SharedInterest(NamedTuple):
    iou: float  # |S∩G| / |S∪G|
    gtc: float  # |S∩G| / |G|   (ground-truth coverage)
    sc: float  # |S∩G| / |S|   (saliency coverage)


def shared_interest(saliency: np.ndarray, truth: np.ndarray) -> SharedInterest:
    """IoU, GTC, SC of one frame; all NaN when G is empty (the frame is skipped), SC NaN when S is empty."""
    s = np.asarray(saliency, dtype=bool)
    g = np.asarray(truth, dtype=bool)
    if s.shape != g.shape:
        raise ValueError(f"saliency {s.shape} and ground truth {g.shape} differ in shape")
    n_g = int(g.sum())
    if n_g == 0:
        return SharedInterest(math.nan, math.nan, math.nan)
    n_s = int(s.sum())
    inter = int((s & g).sum())
    union = n_s + n_g - inter
    return SharedInterest(inter / union, inter / n_g, inter / n_s if n_s else math.nan)


def iou(saliency: np.ndarray, truth: np.ndarray) -> float:
    """|S∩G| / |S∪G|; NaN when G is empty (the frame is skipped)."""
    return shared_interest(saliency, truth).iou


# ------------------------------------------------------------------------------------------------------------
# Saliency statistics
# ------------------------------------------------------------------------------------------------------------


def _column_offsets(width: int) -> np.ndarray:
    """Each pixel column's centre, relative to the image centre, in half-widths (-1 .. 1)."""
    return (np.arange(width, dtype=np.float64) + 0.5 - width / 2.0) / (width / 2.0)


def lateral_centroid(cam_up: np.ndarray) -> float:
    """Signed horizontal centre of saliency mass in half-widths (> 0: right of centre); NaN for a zero map."""
    m = np.asarray(cam_up, dtype=np.float64)
    cols = m.sum(axis=0)
    total = float(cols.sum())
    if total <= 0:
        return math.nan
    return float((cols * _column_offsets(m.shape[1])).sum() / total)


def left_right_balance(cam_up: np.ndarray) -> float:
    """(R - L) / (R + L) of the saliency mass either side of the centre column; NaN without mass."""
    m = np.asarray(cam_up, dtype=np.float64)
    cols = m.sum(axis=0)
    width = m.shape[1]
    left = float(cols[: width // 2].sum())
    right = float(cols[(width + 1) // 2 :].sum())
    if left + right <= 0:
        return math.nan
    return (right - left) / (right + left)


def saliency_statistics(cam_up: np.ndarray) -> dict[str, float]:
    """Every per-frame saliency scalar of :data:`STATISTICS`."""
    m = np.asarray(cam_up, dtype=np.float64)
    return {
        "lateral_centroid": lateral_centroid(m),
        "left_right_balance": left_right_balance(m),
        "mass": float(m.mean()) if m.size else math.nan,
    }


# ------------------------------------------------------------------------------------------------------------
# Correlation and Fisher's z
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Correlation:
    r: float  # Pearson's r, NaN when undefined
    p: float  # two-sided p-value of r = 0
    n: int  # finite pairs used
    reason: str = ""  # why r is NaN ("" when defined)


@dataclass(frozen=True)
class FisherZ:
    z: float  # (atanh r1 - atanh r2) / sqrt(1/(n1-3) + 1/(n2-3))
    p: float  # two-sided
    reason: str = ""


def pearson(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> Correlation:
    """Pearson r over the pairs where both are finite; NaN with a reason for n < 4 or a constant series."""
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    b = np.asarray(y, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"x ({a.size}) and y ({b.size}) differ in length")
    keep = np.isfinite(a) & np.isfinite(b)
    a, b = a[keep], b[keep]
    n = int(a.size)
    if n < MIN_PAIRS:
        return Correlation(math.nan, math.nan, n, f"fewer than {MIN_PAIRS} finite pairs (n={n})")
    for name, v in (("x", a), ("y", b)):
        if np.all(v == v[0]):
            return Correlation(math.nan, math.nan, n, f"{name} is constant")
    res = sps.pearsonr(a, b)
    return Correlation(float(res.statistic), float(res.pvalue), n)


def fisher_z(r1: float, n1: int, r2: float, n2: int) -> FisherZ:
    """Fisher's z test of r1 = r2 for two independent samples (NaN with a reason when undefined)."""
    for name, r, n in (("r1", r1, n1), ("r2", r2, n2)):
        if not math.isfinite(r):
            return FisherZ(math.nan, math.nan, f"{name} is undefined")
        if abs(r) >= 1.0:
            return FisherZ(math.nan, math.nan, f"|{name}| = 1 (atanh is infinite)")
        if n < MIN_PAIRS:
            return FisherZ(math.nan, math.nan, f"n for {name} is {n} < {MIN_PAIRS}")
    z = (math.atanh(r1) - math.atanh(r2)) / math.sqrt(1.0 / (n1 - 3) + 1.0 / (n2 - 3))
    return FisherZ(z, float(2.0 * sps.norm.sf(abs(z))))


# ------------------------------------------------------------------------------------------------------------
# One frame, many frames
# ------------------------------------------------------------------------------------------------------------


def frame_metrics(
    cam_up: np.ndarray,
    semantic: np.ndarray,
    instance: np.ndarray,
    config: InterpretConfig,
    truth: Mapping[str, np.ndarray] | None = None,
) -> dict[str, float]:
    """Every metric of one agent on one frame as flat columns: ``{category}_{metric}``,
    ``concept_{name}_iou``, the statistics and ``salient_fraction``. ``truth``: precomputed
    :func:`category_masks` (shared by the agents of a frame)."""
    s = saliency_mask(cam_up, config)
    masks = (
        truth if truth is not None else category_masks(semantic, instance, config.gt_mask, config.light_truth)
    )
    row: dict[str, float] = {}
    for name in CATEGORIES:
        si = shared_interest(s, masks[name])
        for metric, value in zip(METRICS, si, strict=True):
            row[f"{name}_{metric}"] = value
    for name, mask in concept_masks(semantic).items():
        row[f"concept_{name}_iou"] = iou(s, mask)
    row.update(saliency_statistics(cam_up))
    row["salient_fraction"] = float(s.mean())
    return row


def _metric_block(rows: pd.DataFrame) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for name in CATEGORIES:
        cell: dict[str, Any] = {m: _mean(rows[f"{name}_{m}"]) for m in METRICS}
        cell["n_frames"] = int(rows[f"{name}_iou"].notna().sum())
        cell["n_sc"] = int(rows[f"{name}_sc"].notna().sum())
        out[name] = cell
    return out


def _concept_block(rows: pd.DataFrame) -> dict[str, dict[str, Any]]:
    return {
        name: {
            "iou": _mean(rows[f"concept_{name}_iou"]),
            "n_frames": int(rows[f"concept_{name}_iou"].notna().sum()),
        }
        for name in CONCEPT_CLASSES
    }


def _mean(values: pd.Series) -> float:
    v = values.dropna()
    return float(v.mean()) if len(v) else math.nan


def summarise(frames: pd.DataFrame, agents: Sequence[str]) -> dict[str, Any]:
    """Aggregate a tidy table (one row per frame x agent: ``agent``, ``town``, ``steer_ctrl``, ``steer_traj``
    and the :func:`frame_metrics` columns) into Table 3, the concept table and Table 4 (as nested dicts).

    ``agents[0]`` is the baseline of the Fisher z comparisons.
    """
    missing = [a for a in agents if a not in set(frames["agent"])] if len(frames) else list(agents)
    shared: dict[str, Any] = {}
    concepts: dict[str, Any] = {}
    correlation: dict[str, Any] = {}
    salient: dict[str, float] = {}
    for agent in agents:
        rows = frames[frames["agent"] == agent] if len(frames) else frames
        salient[agent] = _mean(rows["salient_fraction"]) if len(rows) else math.nan
        by_town = {str(t): g for t, g in rows.groupby("town", sort=True)} if len(rows) else {}
        shared[agent] = {
            "all": _metric_block(rows) if len(rows) else {},
            "by_town": {t: _metric_block(g) for t, g in by_town.items()},
        }
        concepts[agent] = {
            "all": _concept_block(rows) if len(rows) else {},
            "by_town": {t: _concept_block(g) for t, g in by_town.items()},
        }
        correlation[agent] = {
            stat: {
                signal: asdict(
                    pearson(rows[stat], rows[signal]) if len(rows) else pearson([], [])  # NaN with a reason
                )
                for signal in SIGNALS
            }
            for stat in STATISTICS
        }
    comparisons: list[dict[str, Any]] = []
    base = agents[0] if agents else ""
    for agent in agents[1:]:
        for stat in STATISTICS:
            for signal in SIGNALS:
                cb, ca = correlation[base][stat][signal], correlation[agent][stat][signal]
                fz = fisher_z(ca["r"], ca["n"], cb["r"], cb["n"])
                r2 = ca["r"] ** 2 / cb["r"] ** 2 if math.isfinite(cb["r"]) and cb["r"] != 0 else math.nan
                comparisons.append(
                    {
                        "baseline": base,
                        "agent": agent,
                        "statistic": stat,
                        "signal": signal,
                        "r_baseline": cb["r"],
                        "r_agent": ca["r"],
                        "n_baseline": cb["n"],
                        "n_agent": ca["n"],
                        "r2_ratio": r2,
                        "z": fz.z,
                        "p": fz.p,
                        "reason": fz.reason,
                    }
                )
    return {
        "shared_interest": shared,
        "concepts": concepts,
        "correlation": correlation,
        "comparisons": comparisons,
        # the salient mask's share of the image: GTC grows with it, so a GTC difference needs it beside
        "salient_fraction": salient,
        "agents_without_frames": missing,
    }


# ------------------------------------------------------------------------------------------------------------
# Tables
# ------------------------------------------------------------------------------------------------------------

ALL_TOWNS = "all"  # the row label of the pooled frames


def _rows_by_town(block: Mapping[str, Any]) -> list[tuple[str, Mapping[str, Any]]]:
    rows = [(t, b) for t, b in sorted(block["by_town"].items())]
    return [*rows, (ALL_TOWNS, block["all"])] if block["all"] else rows


def table_shared_interest(summary: Mapping[str, Any]) -> pd.DataFrame:
    """Table 3: one row per (town, agent), IoU/GTC/SC per category and overall, and the frames counted."""
    records: list[dict[str, Any]] = []
    for agent, block in summary["shared_interest"].items():
        for town, cells in _rows_by_town(block):
            row: dict[str, Any] = {"town": town, "agent": agent}
            for name in CATEGORIES:
                for m in METRICS:
                    row[f"{name} {METRIC_LABELS[m]}"] = cells[name][m]
                row[f"{name} n"] = cells[name]["n_frames"]
            records.append(row)
    return _sorted_by_town(pd.DataFrame.from_records(records))


def table_concepts(summary: Mapping[str, Any]) -> pd.DataFrame:
    """The supplementary concept table: IoU with road, roadline, sidewalk per (town, agent)."""
    records: list[dict[str, Any]] = []
    for agent, block in summary["concepts"].items():
        for town, cells in _rows_by_town(block):
            row: dict[str, Any] = {"town": town, "agent": agent}
            for name in CONCEPT_CLASSES:
                row[f"{name} IoU"] = cells[name]["iou"]
                row[f"{name} n"] = cells[name]["n_frames"]
            records.append(row)
    return _sorted_by_town(pd.DataFrame.from_records(records))


def _sorted_by_town(df: pd.DataFrame) -> pd.DataFrame:
    if df.empty:
        return df
    order = {t: (t == ALL_TOWNS, t) for t in df["town"]}
    df = df.assign(_key=df["town"].map(order)).sort_values("_key", kind="stable").drop(columns="_key")
    return df.reset_index(drop=True)


def table_correlation(summary: Mapping[str, Any], statistic: str | None = None) -> pd.DataFrame:
    """Table 4: per (statistic, signal) each agent's r and n, then each agent against the baseline (R2, z, p).

    ``statistic`` first (the configured one); the others follow.
    """
    stats = list(STATISTICS)
    if statistic is not None:
        stats = [statistic, *(s for s in stats if s != statistic)]
    comps = {(c["agent"], c["statistic"], c["signal"]): c for c in summary["comparisons"]}
    records: list[dict[str, Any]] = []
    for stat in stats:
        for signal in SIGNALS:
            row: dict[str, Any] = {"statistic": stat, "signal": signal}
            for agent, block in summary["correlation"].items():
                row[f"r {agent}"] = block[stat][signal]["r"]
                row[f"n {agent}"] = block[stat][signal]["n"]
            for (agent, s, sig), c in comps.items():
                if s == stat and sig == signal:
                    pair = f"{agent} vs {c['baseline']}"
                    row[f"R2 {pair}"] = c["r2_ratio"]
                    row[f"z {pair}"] = c["z"]
                    row[f"p {pair}"] = c["p"]
            records.append(row)
    return pd.DataFrame.from_records(records)


# ------------------------------------------------------------------------------------------------------------
# Over training seeds: one method's agents together
# ------------------------------------------------------------------------------------------------------------

SEED_NAME = re.compile(r"^(?P<method>.+)_s(?P<seed>\d+)$")  # the study's agent names: tcp_s0, dtcp_s3, ...
METHODS_N_BOOT = 10_000


def seed_groups(agents: Sequence[str]) -> dict[str, list[str]]:
    """Agents named ``METHOD_sN`` (the study's names) grouped by METHOD, in order of first appearance; any
    other name is a group of its own."""
    groups: dict[str, list[str]] = {}
    for agent in agents:
        match = SEED_NAME.match(agent)
        groups.setdefault(match["method"] if match else agent, []).append(agent)
    return groups


def agent_metrics(summary: Mapping[str, Any], statistic: str = "mass") -> dict[str, dict[str, float]]:
    """Each agent's value (mean over its frames, all towns) of every metric the method table compares:
    Shared Interest IoU per category, overall GTC and SC, concept IoU, the salient mask's share of the image,
    and Table 4's r of ``statistic`` against each steering signal. NaN where the agent has no frame for it."""

    def value(x: Any) -> float:
        return math.nan if x is None else float(x)

    out: dict[str, dict[str, float]] = {}
    for agent in summary["shared_interest"]:
        cells = summary["shared_interest"][agent]["all"]
        concepts = summary["concepts"][agent]["all"]
        row: dict[str, float] = {}
        for name in CATEGORIES:
            row[f"{name} IoU"] = value(cells[name]["iou"]) if cells else math.nan
        for metric in ("gtc", "sc"):
            row[f"{OVERALL} {METRIC_LABELS[metric]}"] = value(cells[OVERALL][metric]) if cells else math.nan
        for name in CONCEPT_CLASSES:
            row[f"concept {name} IoU"] = value(concepts[name]["iou"]) if concepts else math.nan
        row["salient fraction"] = value(summary.get("salient_fraction", {}).get(agent))
        for signal in SIGNALS:
            row[f"r {statistic} / {signal}"] = value(summary["correlation"][agent][statistic][signal]["r"])
        out[agent] = row
    return out


def _finite(values: Sequence[float]) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    return arr[np.isfinite(arr)]


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm's step-down adjustment of a family of p values (NaN ones are not in the family and stay NaN):
    the i-th smallest of m becomes max over j <= i of min(1, (m - j + 1) p_(j))."""
    p = np.asarray(p_values, dtype=float)
    out = np.full(p.shape, math.nan)
    idx = np.flatnonzero(np.isfinite(p))
    order = idx[np.argsort(p[idx], kind="stable")]
    m, running = len(order), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out.tolist()


def method_sizes(table: pd.DataFrame) -> dict[str, int]:
    """Method -> its agents in a :func:`table_methods` table (the most that had a value for any metric)."""
    return {c[2:]: int(table[c].max()) for c in table.columns if c.startswith("n ")}


def design_floor(table: pd.DataFrame) -> str:
    """A sentence on the smallest p the method table's design can give: a Mann–Whitney test of n_a against
    n_b agents with every one of one side above the other's, 2 / C(n_a + n_b, n_a), and that times the
    number of metrics after Holm."""
    sizes = method_sizes(table)
    if len(sizes) < 2:
        return ""
    base, parts = next(iter(sizes)), []
    family = max((int(table[c].notna().sum()) for c in table.columns if c.startswith("p Holm ")), default=0)
    for g, n in list(sizes.items())[1:]:
        floor = 2.0 / math.comb(n + sizes[base], n) if n and sizes[base] else math.nan
        holm_floor = min(1.0, family * floor)
        parts.append(f"{g} ({n}) against {base} ({sizes[base]}): {floor:.3g}, {holm_floor:.3g} after Holm")
    return f"The smallest p these sizes allow (complete separation): {'; '.join(parts)}."


def _difference(
    a: np.ndarray, b: np.ndarray, rng: np.random.Generator, n_boot: int, confidence: float
) -> tuple[float, float, float, float]:
    """mean(a) − mean(b), its percentile bootstrap CI (each group's agents resampled with replacement, on
    its own) and the two-sided Mann–Whitney U p; NaN for the CI and p unless both groups have two agents."""
    diff = float(a.mean() - b.mean()) if len(a) and len(b) else math.nan
    if len(a) < 2 or len(b) < 2:
        return diff, math.nan, math.nan, math.nan
    boots = a[rng.integers(0, len(a), (n_boot, len(a)))].mean(axis=1) - b[
        rng.integers(0, len(b), (n_boot, len(b)))
    ].mean(axis=1)
    low, high = _percentile(boots, confidence)
    p = float(sps.mannwhitneyu(a, b, alternative="two-sided").pvalue)
    return diff, low, high, p


def table_methods(
    summary: Mapping[str, Any],
    statistic: str = "mass",
    groups: Mapping[str, Sequence[str]] | None = None,
    n_boot: int = METHODS_N_BOOT,
    seed: int = 0,
    confidence: float = 0.95,
) -> pd.DataFrame:
    """Every metric of :func:`agent_metrics` over each method's training seeds, and each method against the
    first one (the group of the first agent, as Table 4's baseline).

    One row per metric: per method the mean over its agents, their SD (ddof 1) and how many had a value;
    per other method the difference of means, its ``confidence`` bootstrap CI, the Mann–Whitney p and that
    p adjusted by Holm over the table's metrics (each comparison one family). A
    single agent's frames share its weights, so frames are not independent draws of a method: the agents
    are the units here. ``groups``: method → agent names (default :func:`seed_groups`). Empty when no
    method has two agents (Tables 3 and 4 show single agents).
    """
    groups = dict(groups) if groups is not None else seed_groups(list(summary["shared_interest"]))
    unknown = sorted({a for agents in groups.values() for a in agents} - set(summary["shared_interest"]))
    if unknown:
        raise ConfigError(None, "groups", "names of the summary's agents", unknown)
    if not groups or max(len(v) for v in groups.values()) < 2:
        return pd.DataFrame()
    values = agent_metrics(summary, statistic)
    base, others = next(iter(groups)), list(groups)[1:]
    rng = np.random.default_rng(seed)
    records: list[dict[str, Any]] = []
    for metric in next(iter(values.values())):
        arrays = {g: _finite([values[a][metric] for a in agents]) for g, agents in groups.items()}
        row: dict[str, Any] = {"metric": metric}
        for g, arr in arrays.items():
            row[f"mean {g}"] = float(arr.mean()) if len(arr) else math.nan
            row[f"SD {g}"] = float(arr.std(ddof=1)) if len(arr) > 1 else math.nan
            row[f"n {g}"] = len(arr)
        for g in others:
            diff, low, high, p = _difference(arrays[g], arrays[base], rng, n_boot, confidence)
            pair = f"{g} − {base}"
            row[pair], row[f"CI low {pair}"], row[f"CI high {pair}"], row[f"p {pair}"] = diff, low, high, p
        records.append(row)
    table = pd.DataFrame.from_records(records)
    for g in others:  # the table's metrics are one family per comparison
        pair = f"{g} − {base}"
        position = table.columns.get_loc(f"p {pair}") + 1
        table.insert(position, f"p Holm {pair}", holm(table[f"p {pair}"].tolist()))
    return table


def to_markdown(df: pd.DataFrame, digits: int = 3) -> str:
    """The report's markdown table with floats to ``digits`` places, NaN as 'NaN'; "(no rows)" when empty."""
    from dtcp_bench.report.tables import to_markdown as markdown_table

    def cell(v: Any) -> str:
        if isinstance(v, (float, np.floating)):
            return "NaN" if not math.isfinite(float(v)) else f"{float(v):.{digits}f}"
        return str(v)

    if df.empty:
        return "(no rows)"
    return markdown_table(df, cell).rstrip("\n")
