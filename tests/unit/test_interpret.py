"""Interpretability metrics with exact values (EigenCam against a numpy SVD reference, Shared Interest on
hand-made masks, Pearson and Fisher's z by hand) and a smoke run of the driver with two tiny students."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import tiny_student_checkpoint
from scipy import stats as sps

from dtcp_bench.errors import ConfigError
from dtcp_bench.report import interpret as m
from dtcp_bench.report.interpret import InterpretConfig
from dtcp_bench.types import LIGHT_INSTANCE_BASE, LIGHT_LINE_INSTANCE_BASE, SemanticClass

REPO = Path(__file__).resolve().parents[2]

# ---------------------------------------------------------------------------------------------- EigenCam


def _reference(feature_map: np.ndarray) -> np.ndarray:
    """The uncentred EigenCam as DEFINITIONS says, from numpy's SVD: the sign is the one whose projection
    correlates positively with the channel-mean map (written independently of the sum(v1) rule)."""
    c, h, w = feature_map.shape
    x = feature_map.reshape(c, h * w).T.astype(np.float64)
    _, _, vt = np.linalg.svd(x)
    p = x @ vt[0]
    if p @ x.mean(axis=1) < 0:
        p = -p
    p = np.maximum(p, 0)
    return (p / p.max()).reshape(h, w)


def _grad_cam_1_5_7(activations: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """pytorch-grad-cam 1.5.7's EigenCAM of one (C, h, w) float32 activation map on one target layer,
    restated step by step (the package itself needs torchvision, which does not import beside the CPU
    torch build here): utils/svd_on_activations.py ``get_2d_projection`` (centre each channel, numpy SVD,
    project on VT[0], float32), base_cam.py ``compute_cam_per_layer`` (ReLU, ``scale_cam_image`` with the
    resize) and ``aggregate_multi_layers`` (ReLU, mean over one layer, ``scale_cam_image``). cv2.resize
    INTER_LINEAR is stood in for by ``upsample``, checked against its half-pixel samples above.
    Returns (the map before the resize, the final map)."""

    def scale_cam_image(img: np.ndarray) -> np.ndarray:
        img = img - np.min(img)
        return img / (1e-7 + np.max(img))

    reshaped = activations.reshape(activations.shape[0], -1).transpose()
    reshaped = reshaped - reshaped.mean(axis=0)
    _, _, vt = np.linalg.svd(reshaped, full_matrices=True)
    projection = np.float32((reshaped @ vt[0, :]).reshape(activations.shape[1:]))
    cam = scale_cam_image(np.maximum(projection, 0))
    final = scale_cam_image(np.maximum(m.upsample(cam, size), 0))
    return cam, final


def test_uncentred_eigencam_matches_a_numpy_svd_reference() -> None:
    rng = np.random.default_rng(0)
    for f in (rng.normal(size=(16, 5, 7)), np.maximum(rng.normal(size=(32, 4, 4)), 0)):
        cam = m.eigencam(f, "uncentred")
        assert cam.shape == f.shape[1:] and cam.min() >= 0 and cam.max() == 1.0
        np.testing.assert_allclose(cam, _reference(f), atol=1e-12)


def test_default_eigencam_is_pytorch_grad_cams() -> None:
    rng = np.random.default_rng(0)
    # post-ReLU maps like layer 4's, a signed map, and the student's own shape (128 x 8 x 8)
    maps = [
        np.maximum(rng.normal(size=(32, 4, 4)), 0),
        rng.normal(size=(16, 5, 7)),
        np.maximum(rng.normal(size=(128, 8, 8)), 0) * rng.uniform(0, 2, (128, 1, 1)),
    ]
    for f in (a.astype(np.float32) for a in maps):
        size = (8 * f.shape[1], 8 * f.shape[2])
        want_small, want = _grad_cam_1_5_7(f, size)
        cam = m.eigencam(f)
        np.testing.assert_allclose(cam, want_small, atol=1e-6)
        np.testing.assert_allclose(m.saliency_map(cam, size), want, atol=1e-6)
        assert m.saliency_map(cam, size).min() == 0.0 and m.saliency_map(cam, size).max() == pytest.approx(
            1.0
        )
    assert InterpretConfig().eigencam == "grad_cam"
    # the two variants differ: centring removes the mean pattern the uncentred map follows
    f = np.maximum(rng.normal(size=(32, 6, 6)), 0).astype(np.float32)
    assert not np.allclose(m.eigencam(f), m.eigencam(f, "uncentred"), atol=1e-3)
    with pytest.raises(ValueError, match="variant"):
        m.eigencam(f, "centred")  # type: ignore[arg-type]


def test_eigencam_of_a_rank_one_map_is_its_spatial_factor() -> None:
    rng = np.random.default_rng(1)
    u = rng.uniform(0.1, 2.0, 12)  # channel loadings
    v = rng.uniform(0.0, 3.0, (4, 6))  # spatial pattern
    cam = m.eigencam(u[:, None, None] * v[None], "uncentred")
    np.testing.assert_allclose(cam, v / v.max(), atol=1e-12)
    # loadings of mixed sign but positive sum: the map still follows v (the channel mean is mean(u) * v)
    u2 = np.array([3.0, -1.0, 0.5])
    np.testing.assert_allclose(m.eigencam(u2[:, None, None] * v[None], "uncentred"), v / v.max(), atol=1e-12)


def test_uncentred_eigencam_sign_is_anchored_to_the_data_not_to_the_svd() -> None:
    rng = np.random.default_rng(2)
    f = rng.normal(size=(8, 6, 6))

    def cam_of(a: np.ndarray) -> np.ndarray:
        return m.eigencam(a, "uncentred")

    cam = cam_of(f)
    np.testing.assert_allclose(cam_of(3.0 * f), cam, atol=1e-12)
    np.testing.assert_allclose(cam_of(f[::-1]), cam, atol=1e-12)  # channel order is irrelevant
    # negating the map negates the projection (v1 is unchanged: sum(v1) > 0 still), so the saliency moves
    # exactly to where it was not: disjoint supports that cover every position with a non-zero projection
    neg = cam_of(-f)
    assert not np.any((cam > 0) & (neg > 0))
    assert np.all((cam > 0) | (neg > 0))
    # a non-negative rank-one map negated has no positively activated position at all
    v = rng.uniform(0.5, 1.0, (3, 3))
    np.testing.assert_array_equal(cam_of(-(np.ones(4)[:, None, None] * v[None])), np.zeros((3, 3)))


def test_eigencam_degenerate_maps() -> None:
    for variant in ("grad_cam", "uncentred"):
        np.testing.assert_array_equal(m.eigencam(np.zeros((4, 3, 3)), variant), np.zeros((3, 3)))
    np.testing.assert_array_equal(m.eigencam(np.full((4, 3, 3), 2.0), "uncentred"), np.ones((3, 3)))
    # centred, a constant map has nothing left: all zero, as pytorch-grad-cam's 0 / (1e-7 + 0)
    np.testing.assert_array_equal(m.eigencam(np.full((4, 3, 3), 2.0)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        m.eigencam(np.full((2, 2, 2), np.nan))
    with pytest.raises(ValueError, match=r"\(C, h, w\)"):
        m.eigencam(np.zeros((3, 3)))


# ------------------------------------------------------------------------------------------- upsample, mask


def test_upsample_is_exact_on_constants_and_uses_half_pixel_centres() -> None:
    for value in (0.7, 1.0 / 3.0, 0.1):
        up = m.upsample(np.full((4, 4), value), (64, 48))
        assert up.shape == (64, 48) and np.all(up == value)
    # [0, 1] to 4 columns: sources at -0.25 (clamped), 0.25, 0.75, 1.25 (clamped), as cv2.resize
    np.testing.assert_array_equal(m.upsample(np.array([[0.0, 1.0]]), (1, 4)), [[0.0, 0.25, 0.75, 1.0]])
    np.testing.assert_array_equal(m.upsample(np.array([[2.0], [4.0]]), (4, 1))[:, 0], [2.0, 2.5, 3.5, 4.0])
    a = np.arange(12.0).reshape(3, 4)
    np.testing.assert_array_equal(m.upsample(a, (3, 4)), a)  # same size: identity


def test_max_fraction_mask_threshold_is_a_fraction_of_the_maximum() -> None:
    cam = np.array([[0.0, 0.2, 0.4], [0.5, 0.8, 0.9]])
    # 0.5 x 0.9 = 0.45; 0.6 x 0.9 = 0.54; the same fractions of a map scaled by 1/2
    mask = m.binarise_max_fraction
    np.testing.assert_array_equal(mask(cam, 0.5), [[False, False, False], [True, True, True]])
    np.testing.assert_array_equal(mask(cam, 0.6), [[False, False, False], [False, True, True]])
    np.testing.assert_array_equal(mask(cam / 2, 0.6), mask(cam, 0.6))
    np.testing.assert_array_equal(mask(cam, 0.0), cam > 0)
    np.testing.assert_array_equal(mask(cam, 1.0), cam == 0.9)
    assert not mask(np.zeros((2, 2)), 0.0).any()
    config = InterpretConfig(binarise="max_fraction", threshold=0.5)
    np.testing.assert_array_equal(m.saliency_mask(cam, config), mask(cam, 0.5))
    with pytest.raises(ConfigError, match="threshold"):
        InterpretConfig(threshold=1.5)
    with pytest.raises(ConfigError, match="statistic"):
        InterpretConfig(statistic="centroid")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="binarise"):
        InterpretConfig(binarise="otsu")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="num_std"):
        InterpretConfig(num_std=-1.0)


def _binarize_std_reference(batch: np.ndarray, num_std: float = 1) -> np.ndarray:
    """Shared Interest's ``util.binarize_std`` (mitvis/shared-interest), restated: normalize_0to1 over each
    map, then >= mean + num_std * np.std of the normalised map."""
    axis = (1, 2)
    lo = batch.min(axis=axis, keepdims=True)
    hi = batch.max(axis=axis, keepdims=True)
    normalized = (batch - lo) / (hi - lo)
    mean = normalized.mean(axis=axis, keepdims=True)
    std = normalized.std(axis=axis, keepdims=True)
    return (normalized >= mean + num_std * std).astype("uint8")


def test_default_mask_is_shared_interests_mean_plus_one_std() -> None:
    cam = np.array([[0.0, 0.2, 0.4], [0.5, 0.8, 0.9]])
    # normalised: 0, 2/9, 4/9, 5/9, 8/9, 1; mean 14/27 = 0.519; population std 0.349; threshold 0.868
    np.testing.assert_array_equal(m.binarise_std(cam), [[False, False, False], [False, True, True]])
    np.testing.assert_array_equal(m.binarise_std(cam, 0.0), [[False, False, False], [True, True, True]])
    assert InterpretConfig().binarise == "mean_std" and InterpretConfig().num_std == 1.0
    np.testing.assert_array_equal(m.saliency_mask(cam, InterpretConfig()), m.binarise_std(cam))
    rng = np.random.default_rng(3)
    maps = rng.gamma(2.0, size=(5, 32, 24))
    for k in (0.0, 1.0, 2.0):
        want = _binarize_std_reference(maps, k).astype(bool)
        got = np.stack([m.binarise_std(a, k) for a in maps])
        np.testing.assert_array_equal(got, want)
    assert not m.binarise_std(np.full((3, 3), 0.4)).any()  # constant: nothing salient (the reference: NaN)
    # a ramp k/100, k = 0..100: mean 0.5, std sqrt((101^2 - 1) / 12) / 100 = 0.2915, so mean + 1 std keeps
    # k >= 80 (21 pixels) where half the maximum keeps k >= 50 (51 pixels)
    ramp = np.arange(101.0)[None, :] / 100.0
    assert m.binarise_std(ramp).sum() == 21 and m.binarise_std(ramp)[0, 80]
    assert m.binarise_max_fraction(ramp, 0.5).sum() == 51


# ------------------------------------------------------------------------------------------ Shared Interest


def _masks() -> tuple[np.ndarray, np.ndarray]:
    s = np.zeros((4, 4), dtype=bool)
    g = np.zeros((4, 4), dtype=bool)
    s[0, 0:4] = True
    s[1, 0] = True  # |S| = 5
    g[0, 2:4] = True
    g[2, 2] = True  # |G| = 3, |S∩G| = 2, |S∪G| = 6
    return s, g


def test_shared_interest_exact_values() -> None:
    s, g = _masks()
    si = m.shared_interest(s, g)
    assert si == (2 / 6, 2 / 3, 2 / 5)
    assert m.iou(s, g) == 2 / 6
    assert all(math.isnan(v) for v in m.shared_interest(s, np.zeros_like(g)))  # empty G: skipped
    empty_s = m.shared_interest(np.zeros_like(s), g)
    assert empty_s.iou == 0.0 and empty_s.gtc == 0.0 and math.isnan(empty_s.sc)
    assert m.shared_interest(g, g) == (1.0, 1.0, 1.0)


def test_ground_truth_boxes_pixels_and_concepts() -> None:
    sem = np.zeros((6, 6), dtype=np.uint8)
    inst = np.zeros((6, 6), dtype=np.int32)
    sem[1, 1] = sem[1, 2] = sem[2, 1] = SemanticClass.PEDESTRIAN  # an L-shaped walker, id 7
    inst[1, 1] = inst[1, 2] = inst[2, 1] = 7
    sem[4, 4] = SemanticClass.LIGHT_RED  # approach 3's stop line (its own id) and signal head
    sem[5, 5] = SemanticClass.LIGHT_RED
    inst[4, 4] = LIGHT_LINE_INSTANCE_BASE + 3
    inst[5, 5] = LIGHT_INSTANCE_BASE + 3
    sem[0, 5] = SemanticClass.EGO
    sem[3, :] = SemanticClass.ROAD
    sem[5, 0] = SemanticClass.SIDEWALK
    boxes = m.category_masks(sem, inst, "box", "signal_and_line")  # head and line boxed together
    assert boxes["pedestrians"].sum() == 4 and boxes["pedestrians"][1:3, 1:3].all()
    assert boxes["traffic_lights"].sum() == 4 and boxes["traffic_lights"][4:6, 4:6].all()
    assert not boxes["vehicles"].any() and not boxes["cyclists"].any()
    np.testing.assert_array_equal(boxes["overall"], boxes["pedestrians"] | boxes["traffic_lights"])
    pixels = m.category_masks(sem, inst, "pixels", "signal_and_line")
    assert pixels["pedestrians"].sum() == 3 and pixels["traffic_lights"].sum() == 2
    signal = m.category_masks(sem, inst, "box")  # the default: the signal head only
    assert signal["traffic_lights"].sum() == 1 and signal["traffic_lights"][5, 5]
    assert m.category_masks(sem, inst, "pixels")["traffic_lights"].sum() == 1
    concepts = m.concept_masks(sem)
    assert concepts["road"].sum() == 6 and concepts["sidewalk"].sum() == 1 and not concepts["roadline"].any()
    # saliency on rows 3-5: road IoU 6/18, sidewalk 1/18
    s = np.zeros((6, 6))
    s[3:, :] = 1.0
    row = m.frame_metrics(
        s, sem, inst, InterpretConfig(gt_mask="box", binarise="max_fraction", light_truth="signal_and_line")
    )
    assert row["concept_road_iou"] == 6 / 18 and row["concept_sidewalk_iou"] == 1 / 18
    assert math.isnan(row["concept_roadline_iou"]) and math.isnan(row["vehicles_iou"])
    assert row["traffic_lights_gtc"] == 1.0 and row["traffic_lights_sc"] == 4 / 18
    assert row["pedestrians_gtc"] == 0.0 and row["salient_fraction"] == 0.5


def test_summary_skips_empty_ground_truth_and_groups_by_town() -> None:
    def row(agent: str, town: str, iou: float, steer: float, stat: float) -> dict[str, float | str]:
        r: dict[str, float | str] = {"agent": agent, "town": town, "steer_ctrl": steer, "steer_traj": -steer}
        for name in m.CATEGORIES:
            for metric in m.METRICS:
                r[f"{name}_{metric}"] = math.nan
        r["vehicles_iou"] = r["vehicles_gtc"] = r["vehicles_sc"] = iou
        for name in m.CONCEPT_CLASSES:
            r[f"concept_{name}_iou"] = iou
        r.update({"lateral_centroid": stat, "left_right_balance": stat, "mass": 0.5, "salient_fraction": iou})
        return r

    rows = [
        row("tcp", "a", 0.2, 0.1, 0.3),
        row("tcp", "a", math.nan, 0.2, 0.1),  # no vehicle in view: skipped
        row("tcp", "b", 0.6, 0.3, 0.4),
        row("tcp", "b", 0.1, 0.4, 0.0),
    ]
    summary = m.summarise(pd.DataFrame(rows), ["tcp"])
    veh = summary["shared_interest"]["tcp"]
    assert veh["all"]["vehicles"]["iou"] == pytest.approx(0.3) and veh["all"]["vehicles"]["n_frames"] == 3
    assert veh["by_town"]["a"]["vehicles"]["iou"] == 0.2 and veh["by_town"]["a"]["vehicles"]["n_frames"] == 1
    assert veh["by_town"]["b"]["vehicles"]["iou"] == pytest.approx(0.35)
    assert math.isnan(veh["all"]["pedestrians"]["iou"]) and veh["all"]["pedestrians"]["n_frames"] == 0
    corr = summary["correlation"]["tcp"]["lateral_centroid"]["steer_ctrl"]
    expected = sps.pearsonr([0.3, 0.1, 0.4, 0.0], [0.1, 0.2, 0.3, 0.4]).statistic
    assert corr["n"] == 4 and corr["r"] == pytest.approx(expected)
    assert math.isnan(summary["correlation"]["tcp"]["mass"]["steer_ctrl"]["r"])  # constant statistic
    assert summary["salient_fraction"]["tcp"] == pytest.approx(
        0.3
    )  # the frames with a value: (0.2+0.6+0.1)/3
    table = m.table_shared_interest(summary)
    assert list(table["town"]) == ["a", "b", "all"]
    assert "| town | agent |" in m.to_markdown(m.table_concepts(summary))


# ---------------------------------------------------------------------------------------------- statistics


def test_lateral_statistics() -> None:
    cam = np.zeros((2, 4))
    cam[:, 3] = 1.0  # all mass in the rightmost column: centre at +0.75 half-widths
    assert m.lateral_centroid(cam) == 0.75 and m.left_right_balance(cam) == 1.0
    cam[:, 0] = 1.0
    assert m.lateral_centroid(cam) == 0.0 and m.left_right_balance(cam) == 0.0
    odd = np.array([[1.0, 5.0, 3.0]])  # the centre column counts for neither side
    assert m.left_right_balance(odd) == (3 - 1) / (3 + 1)
    assert m.lateral_centroid(odd) == pytest.approx((1 * -2 / 3 + 3 * 2 / 3) / 9)
    zero = np.zeros((2, 2))
    assert math.isnan(m.lateral_centroid(zero)) and math.isnan(m.left_right_balance(zero))
    assert m.saliency_statistics(np.full((2, 2), 0.25))["mass"] == 0.25


def test_pearson_and_fisher_z_by_hand() -> None:
    x = [1.0, 2.0, 3.0, 4.0, 5.0]
    y = [2.0, 1.0, 4.0, 3.0, 5.0]
    # cov = 8/4, var = 10/4 each → r = 0.8
    c = m.pearson(x, y)
    assert c.r == pytest.approx(0.8, abs=1e-12) and c.n == 5 and c.reason == ""
    assert c.p == pytest.approx(sps.pearsonr(x, y).pvalue)
    c_nan = m.pearson([*x, math.nan], [*y, 1.0])  # the non-finite pair is dropped
    assert c_nan.n == 5 and c_nan.r == pytest.approx(0.8, abs=1e-12)
    f = m.fisher_z(0.5, 103, 0.3, 103)
    z = (math.atanh(0.5) - math.atanh(0.3)) / math.sqrt(2 / 100)
    assert f.z == pytest.approx(z, abs=1e-12) and f.p == pytest.approx(2 * (1 - sps.norm.cdf(z)), abs=1e-12)
    # the paper's steer-ctrl row: +0.122 against -0.223 → z = 7.84 at n ≈ 8000 frames each (not given)
    assert m.fisher_z(0.122, 8000, -0.223, 8000).z > 7


def test_degenerate_correlations_are_nan_with_a_reason() -> None:
    assert m.pearson([1.0, 2.0, 3.0], [1.0, 2.0, 4.0]).reason.startswith("fewer than 4")
    assert math.isnan(m.pearson([1.0, 2.0, 3.0], [1.0, 2.0, 4.0]).r)
    const = m.pearson([1.0, 1.0, 1.0, 1.0], [1.0, 2.0, 3.0, 4.0])
    assert math.isnan(const.r) and const.reason == "x is constant"
    assert m.pearson([1.0, 2.0, 3.0, 4.0], [0.0] * 4).reason == "y is constant"
    assert math.isnan(m.fisher_z(math.nan, 10, 0.2, 10).z)
    assert m.fisher_z(1.0, 10, 0.2, 10).reason.startswith("|r1| = 1")
    assert m.fisher_z(0.1, 3, 0.2, 10).reason == "n for r1 is 3 < 4"


# ------------------------------------------------------------------------------------- over training seeds


def _summary(values: dict[str, dict[str, float | None]]) -> dict[str, object]:
    """A summary in :func:`m.summarise`'s layout, with agent -> {category or concept or "r": value} and every
    other cell 0.5 (an absent key is a category the agent saw on no frame: None)."""
    out: dict[str, dict[str, object]] = {"shared_interest": {}, "concepts": {}, "correlation": {}}
    for agent, v in values.items():
        out["shared_interest"][agent] = {
            "all": {c: {"iou": v.get(c), "gtc": 0.5, "sc": 0.5, "n_frames": 1} for c in m.CATEGORIES},
            "by_town": {},
        }
        out["concepts"][agent] = {"all": {c: {"iou": 0.5, "n_frames": 1} for c in m.CONCEPT_CLASSES}}
        out["correlation"][agent] = {
            st: {sig: {"r": v.get("r", 0.5), "n": 9} for sig in m.SIGNALS} for st in m.STATISTICS
        }
        out.setdefault("salient_fraction", {})[agent] = v.get("salient", 0.5)
    return out


def test_seed_groups_follow_the_study_names() -> None:
    assert m.seed_groups(["tcp_s0", "dtcp_s0", "tcp_s1", "dtcp15_s3", "rule_based", "a_s"]) == {
        "tcp": ["tcp_s0", "tcp_s1"],
        "dtcp": ["dtcp_s0"],
        "dtcp15": ["dtcp15_s3"],
        "rule_based": ["rule_based"],
        "a_s": ["a_s"],
    }


def test_method_table_by_hand() -> None:
    summary = _summary(
        {
            "tcp_s0": {"overall": 0.1, "pedestrians": 0.2, "r": 0.1, "salient": 0.1},
            "tcp_s1": {"overall": 0.3, "r": 0.3, "salient": 0.2},  # no walker in view: pedestrians None
            "dtcp_s0": {"overall": 0.4, "pedestrians": 0.1, "r": 0.5, "salient": 0.3},
            "dtcp_s1": {"overall": 0.6, "pedestrians": 0.3, "r": 0.7, "salient": 0.5},
        }
    )
    flat = m.table_methods(summary)
    # 2 against 2 agents: at best 2 / C(4, 2) = 1/3; over the 9 metrics with a p Holm makes that 1
    assert m.design_floor(flat) == (
        "The smallest p these sizes allow (complete separation): "
        "dtcp (2) against tcp (2): 0.333, 1 after Holm."
    )
    table = flat.set_index("metric")
    row = table.loc["overall IoU"]
    assert row["mean tcp"] == pytest.approx(0.2) and row["mean dtcp"] == pytest.approx(0.5)
    assert row["SD tcp"] == pytest.approx(math.sqrt(0.02)) and row["n tcp"] == 2
    assert row["dtcp − tcp"] == pytest.approx(0.3)
    # two agents a side: the resampled difference is one of 0.1 ... 0.5, its ends each with odds 1/16 > 2.5 %
    assert row["CI low dtcp − tcp"] == pytest.approx(0.1) and row["CI high dtcp − tcp"] == pytest.approx(0.5)
    # Mann-Whitney U = 4 of 4: exact two-sided p = 2 / C(4, 2)
    assert row["p dtcp − tcp"] == pytest.approx(1 / 3)
    peds = table.loc["pedestrians IoU"]  # one TCP agent had a value: a mean, but no SD, CI or p
    assert peds["n tcp"] == 1 and peds["mean tcp"] == pytest.approx(0.2) and math.isnan(peds["SD tcp"])
    assert peds["dtcp − tcp"] == pytest.approx(0.0) and math.isnan(peds["p dtcp − tcp"])
    assert math.isnan(peds["CI low dtcp − tcp"])
    r = table.loc["r mass / steer_ctrl"]
    assert r["mean dtcp"] == pytest.approx(0.6) and r["dtcp − tcp"] == pytest.approx(0.4)
    assert table.loc["overall GTC", "dtcp − tcp"] == pytest.approx(0.0)
    assert table.loc["salient fraction", "dtcp − tcp"] == pytest.approx(0.25)
    # Holm over the rows with a p: overall IoU, salient fraction and both r at 1/3 (the smallest of 9),
    # GTC, SC and the concepts at 1 (tied values): every adjusted p is 1
    assert table["p Holm dtcp − tcp"].dropna().tolist() == [1.0] * 9
    assert math.isnan(table.loc["pedestrians IoU", "p Holm dtcp − tcp"])
    assert list(table.index[:5]) == [f"{c} IoU" for c in m.CATEGORIES]


def test_holm_by_hand() -> None:
    # sorted 0.01, 0.03, 0.04 of m = 3: 3 x 0.01, then max(0.03, 2 x 0.03), then max(0.06, 1 x 0.04)
    out = m.holm([0.01, 0.04, 0.03, math.nan])
    assert out[:3] == pytest.approx([0.03, 0.06, 0.06]) and math.isnan(out[3])
    assert m.holm([0.5, 0.9]) == [1.0, 1.0] and m.holm([]) == []


def test_method_table_is_empty_for_single_agents_and_refuses_unknown_names() -> None:
    summary = _summary({"tcp": {"overall": 0.1}, "dtcp": {"overall": 0.2}})
    assert m.table_methods(summary).empty
    grouped = m.table_methods(summary, groups={"both": ["tcp", "dtcp"]}).set_index("metric")
    assert grouped.loc["overall IoU", "mean both"] == pytest.approx(0.15)
    with pytest.raises(ConfigError, match="groups"):
        m.table_methods(summary, groups={"tcp": ["tcp", "tcp_s9"]})


def test_report_interpret_imports_neither_torch_nor_gymnasium() -> None:
    code = (
        "import sys, dtcp_bench.report.interpret; "
        "print(sorted(m for m in ('torch', 'gymnasium', 'highway_env') if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"


# ---------------------------------------------------------------------------------------------- driver smoke


SIZE = 64


def _student(tmp_path: Path, name: str, seed: int | None = None) -> Path:
    """A tiny random student checkpoint and its agent spec, named ``name`` (weights from ``seed``, by default
    the name's length)."""
    seed = len(name) if seed is None else seed
    ckpt = tiny_student_checkpoint(tmp_path / f"{name}.pt", SIZE, seed=seed, model=name.split("_")[0])
    spec = tmp_path / f"{name}.toml"
    spec.write_text(
        f'name = "{name}"\nentry_point = "dtcp_bench.policy.agent:TCPAgent"\ncheckpoint = "{ckpt.name}"\n'
    )
    return spec


@pytest.mark.parametrize("driver", ["own", "first", "rule_based"])
def test_driver_smoke_writes_every_output_for_both_agents(tmp_path: Path, driver: str) -> None:
    from dtcp_bench.evaluate.interpret_run import (
        FIGURE_FILE,
        INTERPRET_FILE,
        TABLE_FILES,
        TABLES_MD,
        interpret,
    )

    specs = [_student(tmp_path, "tcp"), _student(tmp_path, "dtcp")]
    out = tmp_path / "out"
    result = interpret(
        specs,
        "smoke",
        out,
        seeds=[0],
        max_routes=1,
        max_steps=30,
        stride=10,
        driver=driver,
        env_config={"camera": {"width": SIZE, "height": SIZE}},
        progress=False,
    )
    for name in (INTERPRET_FILE, TABLES_MD, FIGURE_FILE, *TABLE_FILES.values()):
        assert (out / name).is_file(), name
    saved = json.loads((out / INTERPRET_FILE).read_text())
    assert [a["name"] for a in saved["agents"]] == ["tcp", "dtcp"] and saved["n_frames"] == 3
    assert set(saved["shared_interest"]) == {"tcp", "dtcp"} and set(saved["correlation"]) == {"tcp", "dtcp"}
    assert saved["driver"]["mode"] == driver
    if driver != "own":
        assert saved["driver"]["name"] == ("tcp" if driver == "first" else "rule_based")
    assert {f["step"] for f in saved["frames"]} == {0, 10, 20} and len(saved["frames"]) == 6
    assert saved["n_frames_by_agent"] == {"tcp": 3, "dtcp": 3}
    if driver == "own":  # each agent on its own run: the two agents' frames are different pictures
        by_agent = {a: [f for f in saved["frames"] if f["agent"] == a] for a in ("tcp", "dtcp")}
        assert [f["step"] for f in by_agent["tcp"]] == [0, 10, 20] == [f["step"] for f in by_agent["dtcp"]]
    else:  # a shared driver: both agents scored on the same frames, so the ground truth agrees
        for a, b in zip(saved["frames"][::2], saved["frames"][1::2], strict=True):
            assert a["step"] == b["step"] and a["agent"] != b["agent"]
            # which categories are in view is the ground truth's alone: the same for both agents (a
            # category not in view has no IoU, written as null)
            for name in m.CATEGORIES:
                assert (a[f"{name}_iou"] is None) == (b[f"{name}_iou"] is None), name
    assert result["comparisons"][0]["baseline"] == "tcp" and result["comparisons"][0]["agent"] == "dtcp"
    assert all(0.0 <= f["salient_fraction"] <= 1.0 for f in saved["frames"])
    tables_md = (out / TABLES_MD).read_text()
    assert "Table 4" in tables_md
    # each table names the definitions that produced it, the frames included
    frames = "each agent on the frames of its own runs" if driver == "own" else f"({driver} drives)"
    assert tables_md.count(frames) == 3 and tables_md.count("pytorch-grad-cam 1.5.7") >= 3
    # agents not named METHOD_sN are single agents: no table over training seeds
    assert "Over training seeds" not in tables_md and saved["methods"] == []
    assert "mean + 1 std" in tables_md and "traffic lights = signal heads." in tables_md


def test_driver_in_two_processes_gives_the_serial_outputs_and_the_table_over_seeds(tmp_path: Path) -> None:
    from dtcp_bench.evaluate.interpret_run import INTERPRET_FILE, TABLE_FILES, TABLES_MD, interpret

    names = ("tcp_s0", "tcp_s1", "dtcp_s0", "dtcp_s1")
    specs = [_student(tmp_path, name, seed) for seed, name in enumerate(names)]  # four different networks
    saved = {}
    for workers in (1, 2):
        out = tmp_path / f"out{workers}"
        interpret(
            specs,
            "smoke",
            out,
            seeds=[0, 1],
            max_routes=1,
            max_steps=20,
            stride=10,
            env_config={"camera": {"width": SIZE, "height": SIZE}},
            progress=False,
            workers=workers,
        )
        saved[workers] = json.loads((out / INTERPRET_FILE).read_text())
        saved[workers]["csv"] = (out / TABLE_FILES["methods"]).read_text()
        saved[workers]["md"] = (out / TABLES_MD).read_text()
    assert saved[2] == saved[1]
    # the frames in the serial order: route, seed, then agent
    order = [(f["seed"], f["agent"], f["step"]) for f in saved[1]["frames"]]
    assert order == [(seed, a, step) for seed in (0, 1) for a in names for step in (0, 10)]
    methods = {row["metric"]: row for row in saved[1]["methods"]}
    road = methods["concept road IoU"]  # every frame has road pixels
    by_agent = [saved[1]["concepts"][a]["all"]["road"]["iou"] for a in ("tcp_s0", "tcp_s1")]
    assert road["n tcp"] == 2 and road["mean tcp"] == pytest.approx(np.mean(by_agent))
    assert by_agent[0] != by_agent[1] and road["SD tcp"] == pytest.approx(np.std(by_agent, ddof=1))
    assert "Over training seeds" in saved[1]["md"] and "(tcp 2, dtcp 2)" in saved[1]["md"]
    with pytest.raises(ConfigError, match="workers"):
        interpret(specs, "smoke", tmp_path / "bad", workers=0, progress=False)


def test_cli_interpret_help_and_errors(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from dtcp_bench.cli import app

    runner = CliRunner()
    shown = runner.invoke(app, ["interpret", "--help"])
    assert shown.exit_code == 0
    for option in ("--agents", "--suite", "--max-steps", "--stride", "--threshold", "--driver", "--binarise"):
        assert option in shown.output
    spec = _student(tmp_path, "tcp")
    args = ["interpret", "--agents", str(spec), "--suite", "smoke", "--out", str(tmp_path / "o")]
    bad = runner.invoke(app, [*args, "--driver", "rule_base"])
    assert bad.exit_code == 2 and 'Did you mean "rule_based"?' in bad.output and "Traceback" not in bad.output
    assert runner.invoke(app, [*args, "--threshold", "2"]).exit_code == 2
    bad_mode = runner.invoke(app, [*args, "--binarise", "otsu"])
    assert bad_mode.exit_code == 2 and "binarise" in bad_mode.output and "Traceback" not in bad_mode.output


def test_driver_refuses_an_agent_without_a_feature_map(tmp_path: Path) -> None:
    from dtcp_bench.evaluate.interpret_run import interpret

    expert = REPO / "agents" / "rule_based.toml"
    with pytest.raises(ConfigError, match="debug dict has"):
        interpret([expert], "smoke", tmp_path, max_routes=1, max_steps=2, stride=1, progress=False)
