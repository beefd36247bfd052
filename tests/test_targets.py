"""Affordance targets: rasterisation, the two-frame gap rule, occlusion, the renderer, the clip filters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from awam_dist.data.targets import (
    ACCEPTED, CAMERA_SHAKE, NO_AFFORDANCE, OFF_CENTRE, FilterCounts, FrameAnnotation, TargetConfig, align_annotations,
    apply_filters, build_fields, camera_motion, camera_shake_filter, central_mask, central_region_filter, jet,
    rasterize, render_heatmap)

H, W = 48, 64
CFG = TargetConfig(point_sigma=0.05)  # 4 px at 48 x 64


def point(t, x, y, **kw):
    return FrameAnnotation(time=t, points=np.array([[x, y]], dtype=float), **kw)


def peak(field):
    y, x = np.unravel_index(int(np.argmax(field)), field.shape)
    return int(x), int(y)


def centroid(field):
    ys, xs = np.mgrid[:field.shape[0], :field.shape[1]]
    return float((field * xs).sum() / field.sum()), float((field * ys).sum() / field.sum())


# ----------------------------------------------------------------------------- rasterisation


def test_point_peak_is_exactly_one_at_the_pixel_and_width_is_sigma():
    f = rasterize(FrameAnnotation(0, points=np.array([[20.0, 15.0]]), point_sigmas=np.array([5.0])), H, W, CFG)
    assert f.dtype == np.float32 and f.shape == (H, W)
    assert f[15, 20] == 1.0 and f.max() == 1.0
    for dy, dx in ((0, 5), (0, -5), (5, 0), (-5, 0)):
        assert f[15 + dy, 20 + dx] == pytest.approx(math.exp(-0.5), abs=1e-5)
    assert f[15, 30] == pytest.approx(math.exp(-2.0), abs=1e-5)


def test_default_sigma_is_a_fraction_of_the_diagonal():
    f = rasterize(point(0, 30, 20), H, W, TargetConfig(point_sigma=4.0 / 80.0))  # diagonal of 48 x 64 is 80
    assert f[20, 34] == pytest.approx(math.exp(-0.5), abs=1e-5)


def test_fractional_point_is_still_peak_normalised():
    f = rasterize(point(0, 20.4, 10.7), H, W, CFG)
    assert f.max() == 1.0 and peak(f) == (20, 11)


def test_box_gaussian_centred_with_sigma_from_box_size():
    cfg = TargetConfig(box_sigma_scale=0.25)
    f = rasterize(FrameAnnotation(0, boxes=np.array([[10.0, 8.0, 30.0, 24.0]])), H, W, cfg)
    assert f[16, 20] == 1.0 and peak(f) == (20, 16)
    assert f[16, 25] == pytest.approx(math.exp(-0.5), abs=1e-5)  # sigma_x = 0.25 * 20
    assert f[20, 20] == pytest.approx(math.exp(-0.5), abs=1e-5)  # sigma_y = 0.25 * 16
    assert f[16, 30] == pytest.approx(math.exp(-2.0), abs=1e-5)  # box edge at 2 sigma


def test_mask_is_blurred_and_peaks_inside():
    mask = np.zeros((H, W), bool)
    mask[10:20, 30:44] = True
    f = rasterize(FrameAnnotation(0, mask=mask), H, W, CFG)
    assert f.max() == 1.0
    assert mask[peak(f)[1], peak(f)[0]]
    assert 0.0 < f[5, 36] < f[9, 36] < f[14, 36]  # decays smoothly outside the mask
    assert f[40, 5] < 1e-6
    assert centroid(f) == pytest.approx((36.5, 14.5), abs=0.05)


def test_several_points_combine_by_maximum():
    f = rasterize(FrameAnnotation(0, points=np.array([[10.0, 10.0], [40.0, 30.0]])), H, W, CFG)
    assert f[10, 10] == 1.0 and f[30, 40] == 1.0


def test_alignment_nearest_within_tolerance():
    idx = align_annotations([0.0, 1.1, 3.4, 7.0], [0, 1, 2, 3, 4, 5], tolerance=0.5)
    assert idx.tolist() == [0, 1, -1, 2, -1, -1]
    idx = align_annotations([2.0, 0.0], [0, 1, 2], tolerance=0.5)  # unsorted annotation times
    assert idx.tolist() == [1, -1, 0]
    assert align_annotations([], [0, 1], 0.5).tolist() == [-1, -1]


def test_build_fields_aligns_by_time_in_seconds():
    anns = [point(0.31, 10, 10), point(0.52, 20, 10)]  # clip at 10 FPS: frames at 0.0 .. 0.5
    res = build_fields(anns, np.arange(6) / 10.0, H, W, CFG)
    assert res.source.tolist() == [-1, -1, -1, 0, -1, 1]
    assert res.annotated.tolist() == [False, False, False, True, False, True]
    assert res.interpolated.tolist() == [False, False, False, False, True, False]


# ----------------------------------------------------------------------------- the two-frame gap rule


@pytest.mark.parametrize("gap", [1, 2])
def test_short_gaps_are_filled_at_interpolated_positions(gap):
    b = gap + 1
    anns = [point(0, 10, 10), point(b, 10 + 12 * b, 10 + 6 * b)]  # annotated at frame 0 and frame b
    res = build_fields(anns, np.arange(b + 1), H, W, CFG)
    assert res.valid.all() and res.num_invalid == 0
    assert res.interpolated.tolist() == [False] + [True] * gap + [False]
    for t in range(1, b):
        assert res.fields[t].max() == 1.0
        assert peak(res.fields[t]) == (10 + 12 * t, 10 + 6 * t)


def test_gap_of_three_stays_empty_and_is_flagged():
    anns = [point(0, 10, 10), point(4, 40, 10)]
    res = build_fields(anns, np.arange(5), H, W, CFG)
    assert res.valid.tolist() == [True, False, False, False, True]
    assert res.unfilled.tolist() == [False, True, True, True, False]
    assert not res.fields[1:4].any()
    assert res.num_invalid == 3 and res.counts()["unfilled"] == 3


def test_edge_gaps_are_flagged():
    anns = [point(1, 10, 10), point(2, 20, 10)]
    res = build_fields(anns, np.arange(5), H, W, CFG)
    assert res.valid.tolist() == [False, True, True, False, False]
    assert res.unfilled.tolist() == [True, False, False, True, True]
    assert not res.fields[[0, 3, 4]].any()
    assert res.num_invalid == 3


def test_mask_gap_interpolates_fields_and_renormalises():
    m0, m2 = np.zeros((H, W), bool), np.zeros((H, W), bool)
    m0[10:14, 10:14] = True
    m2[10:14, 14:18] = True
    res = build_fields([FrameAnnotation(0, mask=m0), FrameAnnotation(2, mask=m2)], [0, 1, 2], H, W, CFG)
    assert res.interpolated.tolist() == [False, True, False]
    expected = 0.5 * res.fields[0].astype(np.float64) + 0.5 * res.fields[2]
    np.testing.assert_allclose(res.fields[1], expected / expected.max(), atol=1e-6)
    assert res.fields[1].max() == 1.0


# ----------------------------------------------------------------------------- occlusion


def test_occluded_points_contribute_nothing():
    pts = np.array([[10.0, 10.0], [40.0, 30.0]])
    f = rasterize(FrameAnnotation(0, points=pts, point_visible=np.array([True, False])), H, W, CFG)
    np.testing.assert_array_equal(f, rasterize(point(0, 10, 10), H, W, CFG))
    vis = np.ones((H, W), bool)
    vis[25:35, 35:45] = False  # an occluder over the second point
    g = rasterize(FrameAnnotation(0, points=pts, visible_mask=vis), H, W, CFG)
    np.testing.assert_array_equal(g, f)


def test_partly_occluded_mask_keeps_only_visible_support():
    mask = np.zeros((H, W), bool)
    mask[10:20, 10:40] = True
    vis = np.ones((H, W), bool)
    vis[:, 25:] = False  # right half of the region hidden
    f = rasterize(FrameAnnotation(0, mask=mask, visible_mask=vis), H, W, CFG)
    np.testing.assert_array_equal(f, rasterize(FrameAnnotation(0, mask=mask & vis), H, W, CFG))
    assert vis[peak(f)[1], peak(f)[0]]
    assert centroid(f)[0] < 22.0  # the full region's centroid would be at x = 24.5
    assert f[15, 38] < 0.05


def test_partly_occluded_box_shrinks_to_its_visible_part():
    vis = np.ones((H, W), bool)
    vis[:, 20:] = False
    f = rasterize(FrameAnnotation(0, boxes=np.array([[10.0, 10.0, 30.0, 20.0]]), visible_mask=vis), H, W, CFG)
    assert peak(f)[0] in (14, 15)  # centre of the visible columns 10..19
    hidden = rasterize(FrameAnnotation(0, boxes=np.array([[22.0, 10.0, 30.0, 20.0]]), visible_mask=vis), H, W, CFG)
    assert not hidden.any()


def test_fully_occluded_frame_stays_empty_and_is_not_interpolated():
    anns = [point(0, 10, 10), point(1, 20, 10, visible=False), point(2, 30, 10)]
    res = build_fields(anns, [0, 1, 2], H, W, CFG)
    assert res.occluded.tolist() == [False, True, False]
    assert res.valid.tolist() == [True, False, True]
    assert not res.fields[1].any() and not res.interpolated.any()
    # An occluded frame cannot anchor a gap either: frame 1 lies between a visible and an occluded frame.
    anns = [point(0, 10, 10), point(2, 30, 10, point_visible=np.array([False]))]
    res = build_fields(anns, [0, 1, 2], H, W, CFG)
    assert res.valid.tolist() == [True, False, False] and res.unfilled.tolist() == [False, True, False]


# ----------------------------------------------------------------------------- the renderer


def test_renderer_identity_on_zero_field():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    out = render_heatmap(img, np.zeros((H, W), np.float32))
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, img)
    frames = rng.integers(0, 256, (3, H, W, 3), dtype=np.uint8)  # leading dims broadcast
    np.testing.assert_array_equal(render_heatmap(frames, np.zeros((3, H, W))), frames)


def test_renderer_moves_a_full_field_pixel_toward_the_top_colour_by_alpha():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    f = np.zeros((H, W), np.float32)
    f[7, 9] = 1.0
    alpha = 0.6
    out = render_heatmap(img, f, alpha_max=alpha)
    top = 255.0 * jet(1.0)
    np.testing.assert_allclose(top, [127.5, 0.0, 0.0])
    expected = np.rint(img[7, 9] + alpha * (top - img[7, 9]))
    np.testing.assert_array_equal(out[7, 9], expected.astype(np.uint8))
    untouched = np.ones((H, W), bool)
    untouched[7, 9] = False
    np.testing.assert_array_equal(out[untouched], img[untouched])
    np.testing.assert_array_equal(render_heatmap(img, f, alpha), out)  # deterministic
    np.testing.assert_array_equal(render_heatmap(img.astype(np.float64) / 255.0, f, alpha), out)  # float input


def test_jet_runs_blue_to_red():
    c = jet(np.array([0.0, 0.5, 1.0]))
    assert c[0].argmax() == 2 and c[1].argmax() == 1 and c[2].argmax() == 0


# ----------------------------------------------------------------------------- clip filters


def shifted_clip(k: float, frames: int = 5, size=(64, 96), seed: int = 0) -> np.ndarray:
    """Frames cropped from one random texture, the window moving k px right and k/2 px down per frame."""
    rng = np.random.default_rng(seed)
    h, w = size
    texture = rng.random((h + 4 * frames + 8, w + 8 * frames + 8))
    texture = (texture + np.roll(texture, 1, 0) + np.roll(texture, 1, 1)) / 3  # a little spatial correlation
    out = []
    for t in range(frames):
        x0, y0 = int(round(k * t)), int(round(k * t / 2))
        out.append(texture[y0:y0 + h, x0:x0 + w])
    return (np.stack(out)[..., None].repeat(3, -1) * 255).astype(np.uint8)


@pytest.mark.parametrize("k", [2, 6])
def test_camera_motion_estimate_within_one_pixel(k):
    motion = camera_motion(shifted_clip(k), downsample=2)
    assert motion.shape == (4, 2)
    # The window moves +k, so the content moves -k.
    np.testing.assert_allclose(motion[:, 0], -k, atol=1.0)
    np.testing.assert_allclose(np.abs(motion[:, 1]), k / 2, atol=1.0)


def test_camera_shake_filter_threshold():
    cfg = TargetConfig(max_camera_motion_px=4.0)
    calm = camera_shake_filter(shifted_clip(2), cfg)
    assert calm.accepted and calm.reason == ACCEPTED and abs(calm.value - math.hypot(2, 1)) < 1.0
    shaky = camera_shake_filter(shifted_clip(6), cfg)
    assert not shaky.accepted and shaky.reason == CAMERA_SHAKE and abs(shaky.value - math.hypot(6, 3)) < 1.0
    assert camera_shake_filter(shifted_clip(0), cfg).value < 0.5


def test_central_region_is_nine_sixteenths():
    m = central_mask(256, 320)
    assert m.sum() == 192 * 240 and m[128, 160] and not m[0, 0]
    assert m[32, 40] and m[223, 279] and not m[31, 40] and not m[32, 39] and not m[224, 279]


def test_central_region_filter_and_counts_accumulate():
    centre = build_fields([point(t, W / 2, H / 2) for t in range(3)], [0, 1, 2], H, W, CFG)
    corner = build_fields([point(0, W / 2, H / 2), point(1, 2, 2), point(2, W / 2, H / 2)], [0, 1, 2], H, W, CFG)
    ok = central_region_filter(centre.fields, centre.valid, CFG)
    assert ok == (True, 0.0, ACCEPTED)
    bad = central_region_filter(corner.fields, corner.valid, CFG)
    assert not bad.accepted and bad.reason == OFF_CENTRE and bad.value == pytest.approx(1 / 3)
    assert central_region_filter(corner.fields, corner.valid, TargetConfig(max_outside_fraction=0.5)).accepted
    # The corner frame is ignored when it is not valid.
    assert central_region_filter(corner.fields, np.array([True, False, True]), CFG).accepted
    empty = central_region_filter(np.zeros((3, H, W)), np.zeros(3, bool), CFG)
    assert not empty.accepted and empty.reason == NO_AFFORDANCE

    counts = FilterCounts()
    frames = shifted_clip(0, frames=3, size=(H, W))
    assert apply_filters(frames, centre.fields, centre.valid, CFG, counts).accepted
    assert not apply_filters(frames, corner.fields, corner.valid, CFG, counts).accepted
    assert not apply_filters(shifted_clip(8, frames=3, size=(H, W)), centre.fields, centre.valid, CFG, counts).accepted
    counts.record(bad)
    counts.reject(CAMERA_SHAKE)
    assert counts.as_dict() == {"clips": 5, "accepted": 1, "rejected": 4,
                                f"rejected/{CAMERA_SHAKE}": 2, f"rejected/{OFF_CENTRE}": 2}
    other = FilterCounts()
    other.merge(counts)
    other.accept()
    assert other.as_dict()["clips"] == 6 and other.as_dict()["accepted"] == 2
