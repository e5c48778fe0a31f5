"""Warped Gaussian-mixture background model and mask -> boxes (thesis Sec. 4.3.2)."""

from __future__ import annotations

import cv2
import numba
import numpy as np
import pytest

from onboard.baselines import synthetic_sequence, texture
from onboard.core.background import AGE_CAP, BackgroundConfig, BackgroundModel
from onboard.core.vec4 import bilinear4h
from onboard.core.blobs import segment_mask
from onboard.core.similarity import pixel_counts, pooled_f1, segmentation_scores

WORLD = texture(700, 700, seed=3)


def _run(seq, config=BackgroundConfig(), warmup=30, egos=None):
    h, w = seq.frames[0].shape[:2]
    model = BackgroundModel(h, w, config)
    scores, masks = [], []
    for k, frame in enumerate(seq.frames):
        ego = seq.prev_from_cur[k] if egos is None else egos[k]
        mask = model.update(frame, ego)
        masks.append(mask)
        if k >= warmup:
            scores.append(segmentation_scores(mask, seq.labels[k]))
    return model, np.mean(scores, axis=0), masks


def test_first_frame_gives_empty_mask_and_counts():
    seq = synthetic_sequence(WORLD, n_frames=2, size_px=(128, 96))
    model = BackgroundModel(96, 128)
    assert model.update(seq.frames[0], None).max() == 0
    model.update(seq.frames[1], seq.prev_from_cur[1])
    assert model.frames_seen == 2
    model.reset()
    assert model.frames_seen == 0


@pytest.mark.parametrize("hold", [False, True])
def test_an_update_that_raises_leaves_the_model_as_it_was(hold):
    # The kernel writes the spare buffer and the update lands after the mask is cleaned, so a
    # raise at the last step leaves the model whole: the engine carries it over the skipped frame
    # instead of restarting it.  Before, the buffers had swapped and frames_seen moved first.
    seq = synthetic_sequence(WORLD, n_frames=8, size_px=(128, 96), velocity_px=(1.5, 0.8))
    unbroken, broken = BackgroundModel(96, 128), BackgroundModel(96, 128)
    for k in range(5):
        unbroken.update(seq.frames[k], seq.prev_from_cur[k])
        broken.update(seq.frames[k], seq.prev_from_cur[k])
    state = (broken.means, broken.variances, broken.weights, broken.frames_seen, broken.learned)

    def fails(mask):
        raise MemoryError("injected")

    broken._clean = fails
    with pytest.raises(MemoryError):
        broken.update(seq.frames[5], seq.prev_from_cur[5], hold=hold)
    del broken._clean
    after = (broken.means, broken.variances, broken.weights, broken.frames_seen, broken.learned)
    assert all(np.array_equal(a, b) for a, b in zip(after, state))
    # frame 5 skipped: frame 6 reaches the model through both motions
    two = seq.prev_from_cur[5] @ seq.prev_from_cur[6]
    unbroken_mask = unbroken.update(seq.frames[6], two)
    assert np.array_equal(broken.update(seq.frames[6], two), unbroken_mask)
    assert np.array_equal(broken.means, unbroken.means)


@pytest.mark.parametrize(
    "velocity, yaw", [((0.0, 0.0), 0.0), ((1.5, 0.8), 0.0), ((1.2, 0.5), 0.004)]
)
def test_f1_after_warmup_on_warped_texture(velocity, yaw):
    seq = synthetic_sequence(WORLD, n_frames=42, size_px=(192, 192), velocity_px=velocity, yaw_rate_rad=yaw)
    _, (p, r, f1), _ = _run(seq)
    assert f1 >= 0.6, (p, r, f1)


def test_fast_start_learns_the_ground_variance_by_the_warm_up_and_sees_a_faint_walker():
    # Still camera, flat grey ground with N(0, 6²) noise per channel.  At the 30th update the
    # start-up rate 1/(n+1) has σ0² at the running mean of the squared residuals (measured 48:
    # 36·(1 + ~1/8) for a running mean's own error, plus 225/31 of the initial variance); at α/w
    # alone it is still 36 + 0.97^30·(225 − 36) ≈ 112 (measured 120).  A square 24 grey levels
    # brighter appearing then is beyond 2.5σ of the first (~17 levels), not of the second (~27).
    rng = np.random.default_rng(5)
    size, n = 64, 31
    frames = [np.clip(120.0 + rng.normal(0.0, 6.0, (size, size, 3)), 0, 255).astype(np.uint8)
              for _ in range(n)]
    frames[-1][20:30, 20:30] = np.clip(frames[-1][20:30, 20:30].astype(np.int16) + 24, 0, 255)
    found, variance = {}, {}
    for fast in (True, False):
        model = BackgroundModel(size, size, BackgroundConfig(fast_start=fast, open_px=0,
                                                             learning_rate=0.03))
        for k, frame in enumerate(frames):
            mask = model.update(frame, None if k == 0 else np.eye(3))
        found[fast] = float((mask[20:30, 20:30] > 0).mean())
        variance[fast] = float(np.median(model.variances[0][:16]))  # rows clear of the square
        assert mask[:16].max() == 0  # no false alarm on the ground either way
    assert 40.0 < variance[True] < 56.0 and variance[False] > 100.0, variance
    assert found[True] > 0.95 and found[False] < 0.4, found


@pytest.mark.parametrize("n_components", [2, 3, 4])  # the age in w_K's lane, or its own block
def test_newly_exposed_ground_starts_up_as_fast_as_the_first_frame(n_components):
    # The camera moves 2 px per frame to the right over flat grey ground with N(0, 6²) noise, so
    # each update exposes two columns at the right edge, which take the thesis's initial variance
    # (the nearest model's largest: 15² here).  Counted per pixel, the start-up gives columns
    # exposed ~14 updates ago the running mean of their squared residuals (measured 57); a
    # schedule counted from the model's first frame is long over by then, and at α/w they keep
    # 36 + 0.97^14·(225 − 36) ≈ 160 (measured 165).  A square 28 grey levels brighter there is
    # beyond 2.5σ of the first (~19 levels), not of the second (~32).
    rng = np.random.default_rng(7)
    h, w, n = 48, 64, 41
    frames = [np.clip(120.0 + rng.normal(0.0, 6.0, (h, w, 3)), 0, 255).astype(np.uint8)
              for _ in range(n)]
    square = (slice(18, 28), slice(w - 32, w - 24))  # exposed 12–16 updates before the last
    frames[-1][square] = np.clip(frames[-1][square].astype(np.int16) + 28, 0, 255)
    step = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    found, variance = {}, {}
    for fast in (True, False):
        model = BackgroundModel(h, w, BackgroundConfig(fast_start=fast, open_px=0,
                                                       learning_rate=0.03,
                                                       n_components=n_components))
        for k, frame in enumerate(frames):
            mask = model.update(frame, None if k == 0 else step)
        found[fast] = float((mask[square] > 0).mean())
        variance[fast] = float(np.median(model.variances[0][:16, w - 32 : w - 24]))
        assert mask[:16].max() == 0  # no false alarm on the ground either way
        age = model._model[..., 5 * n_components].astype(np.float32)
        # each pair of columns one update older than the pair to its right, the newest 1
        for j in range(w // 2):
            assert np.all(age[:, w - 2 * j - 2 : w - 2 * j] == j + 1), j
    assert 40.0 < variance[True] < 70.0 and variance[False] > 140.0, variance
    assert found[True] > 0.95 and found[False] < 0.4, found


def test_learning_rate_is_a_time_constant_unless_set_per_frame():
    cfg = BackgroundConfig(learning_time_s=2.0)
    assert cfg.alpha(10.0) == pytest.approx(0.05) and cfg.alpha(25.0) == pytest.approx(0.02)
    assert cfg.alpha(None) == pytest.approx(1.0 / 30.0)  # unknown rate: the reference 15 fps
    assert cfg.alpha(0.1) == 1.0                           # capped: a frame every 10 s
    assert BackgroundConfig(learning_rate=0.05).alpha(30.0) == 0.05
    # the engine's model learns at its camera's rate
    from onboard.core.engine import Engine, EngineConfig
    from onboard.core.types import CameraModel

    camera = CameraModel.from_sensor(width_px=64, height_px=48, focal_length_mm=4.0,
                                     sensor_width_mm=4.0, sensor_height_mm=3.0, fps=8.0)
    engine = Engine(camera, EngineConfig(background=cfg))
    assert engine._background_model().alpha == pytest.approx(1.0 / 16.0)
    with pytest.raises(ValueError, match="learning_time_s"):
        BackgroundConfig(learning_time_s=0.0)
    # an update after a dropped or budget-skipped frame learns for the time that passed
    assert cfg.alpha(10.0, elapsed_s=0.3) == pytest.approx(0.15)
    assert cfg.alpha(10.0, elapsed_s=0.0) == pytest.approx(0.05)    # no usable time: per frame
    assert BackgroundConfig(learning_rate=0.05).alpha(10.0, elapsed_s=0.3) == 0.05
    grey = np.full((16, 16, 3), 100, np.uint8)
    moved = []
    for elapsed_s in (0.1, 0.3):
        model = BackgroundModel(16, 16, BackgroundConfig(learning_time_s=2.0, fast_start=False),
                                fps=10.0)
        model.update(grey, None, t_us=5_000_000)
        # within λσ_init: learned
        model.update(grey + 10, np.eye(3), t_us=5_000_000 + round(elapsed_s * 1e6))
        moved.append(float(np.median(model.means[0]) - 100.0))
    # the mean moves by ρ·10 with ρ = α/w0, w0 = 1: 0.5 and 1.5 grey levels (half-float exact)
    assert moved == pytest.approx([0.5, 1.5], abs=0.07), moved


def test_nearest_neighbour_drifts_under_slow_yaw_auto_does_not():
    seq = synthetic_sequence(WORLD, n_frames=42, size_px=(192, 192), velocity_px=(0, 0), yaw_rate_rad=0.004)
    f_auto = _run(seq)[1][2]
    f_nn = _run(seq, BackgroundConfig(interpolation="nearest"))[1][2]
    assert f_auto > f_nn + 0.2


def test_brightness_step_floods_for_at_most_two_frames():
    seq = synthetic_sequence(WORLD, n_frames=40, size_px=(160, 160), velocity_px=(1.0, 0.5))
    frames = list(seq.frames)
    for k in range(32, 40):
        frames[k] = np.clip(frames[k].astype(np.float32) * 1.3, 0, 255).astype(np.uint8)
    model = BackgroundModel(160, 160)
    fractions = []
    for k, frame in enumerate(frames):
        mask = model.update(frame, seq.prev_from_cur[k])
        fractions.append(np.mean((mask > 0) & (seq.labels[k] == 0)))
    assert max(fractions[34:]) < 0.05, fractions[30:]
    raw = BackgroundModel(160, 160, BackgroundConfig(compensate_gain=False))
    for k, frame in enumerate(frames):
        mask = raw.update(frame, seq.prev_from_cur[k])
        if k == 33:
            assert np.mean(mask > 0) > 0.3  # without compensation the step does flood


def test_glitch_held_frame_does_not_corrupt_model():
    seq = synthetic_sequence(WORLD, n_frames=44, size_px=(160, 160), velocity_px=(1.0, 0.5))
    glitch = np.array([[1.0, 0, 60.0], [0, 1.0, -45.0], [0, 0, 1.0]])
    egos = list(seq.prev_from_cur)
    egos[36] = egos[36] @ glitch
    egos[37] = np.linalg.inv(glitch) @ egos[37]
    f1 = {}
    for hold in (True, False):
        model = BackgroundModel(160, 160)
        after = []
        for k, frame in enumerate(seq.frames):
            mask = model.update(frame, egos[k], hold=hold and k == 36)
            if k >= 37:
                after.append(segmentation_scores(mask, seq.labels[k])[2])
        f1[hold] = float(np.mean(after))
    assert f1[True] >= 0.8, f1
    assert f1[True] > f1[False] + 0.1, f1


def test_newly_exposed_pixels_are_background():
    seq = synthetic_sequence(WORLD, n_frames=12, size_px=(160, 160), velocity_px=(4.0, 0.0), n_walkers=0)
    model = BackgroundModel(160, 160)
    for k, frame in enumerate(seq.frames):
        mask = model.update(frame, seq.prev_from_cur[k])
    assert np.mean(mask[:, -8:] > 0) < 0.05


def test_segment_mask_finds_blobs_and_drops_speckle():
    mask = np.zeros((100, 120), np.uint8)
    mask[10:35, 20:35] = 255
    mask[60:75, 70:100] = 255
    mask[90, 5] = 255
    _, boxes = segment_mask(mask, min_area_px=30)
    assert len(boxes) == 2
    assert (boxes[0].w_px, boxes[0].h_px) == (30.0, 15.0) or (boxes[0].w_px, boxes[0].h_px) == (15.0, 25.0)
    # DESIGN.md's origin is the top-left pixel's centre: pixels 20..34 span 19.5..34.5
    assert {(b.x_px, b.y_px) for b in boxes} == {(19.5, 9.5), (69.5, 59.5)}


def test_a_blob_box_is_centred_on_its_pixels_and_slices_back_to_them():
    from onboard.core.blobs import pixel_span

    mask = np.zeros((60, 80), np.uint8)
    mask[12:37, 30:45] = 255
    clean, (box,) = segment_mask(mask, min_area_px=30, close_px=1)
    ys, xs = np.nonzero(clean)
    assert (box.cx_px, box.cy_px) == (xs.mean(), ys.mean()) == (37.0, 24.0)
    x0, y0, x1, y1 = pixel_span(box)
    assert (x0, y0, x1, y1) == (30, 12, 45, 37)
    assert clean[y0:y1, x0:x1].all() and clean.sum() == clean[y0:y1, x0:x1].sum()


def test_segment_mask_drops_specks_from_the_mask_too():
    mask = np.zeros((100, 120), np.uint8)
    mask[10:35, 20:35] = 255          # a pedestrian, 375 px
    mask[10:35, 37:39] = 255          # its arm, 2 px away: joined by the closing, kept
    mask[60:64, 70:74] = 255          # a 16 px speck
    mask[90, 5:60] = 255              # a 1 px thin edge
    clean, boxes = segment_mask(mask, min_area_px=30)
    assert len(boxes) == 1 and (boxes[0].x_px, boxes[0].w_px) == (19.5, 19.0)
    assert np.array_equal(clean[:50], mask[:50])      # the kept object, pixel for pixel
    assert not clean[50:].any()                        # speck and edge gone
    assert set(np.unique(clean)) <= {0, 255}



def test_speck_floor_is_an_area_on_the_ground_within_its_pixel_range():
    from onboard.core.blobs import SPECK_AREA_RANGE_PX, speck_area_px

    lo, hi = SPECK_AREA_RANGE_PX
    fx_px = 540.54  # the 512² rig
    assert speck_area_px(12.0 / fx_px, 0.06) == hi            # the rigs' 12 m: as it always was
    assert speck_area_px(40.0 / fx_px, 0.06) == 11            # a 20-px walker at 40 m survives
    assert speck_area_px(200.0 / fx_px, 0.06) == lo           # never down to single pixels
    assert speck_area_px(None, 0.06) == hi                    # no telemetry: the pixel floor
    assert speck_area_px(float("nan"), 0.06) == hi
    assert speck_area_px(0.0, 0.06) == hi

def test_segmentation_scores_known_values():
    gt = np.zeros((10, 10), np.uint8)
    gt[:, :5] = 1
    pred = np.zeros((10, 10), np.uint8)
    pred[:, 3:8] = 255
    p, r, f = segmentation_scores(pred, gt)
    assert (p, r) == pytest.approx((0.4, 0.4))
    assert f == pytest.approx(0.4)


def test_pooled_f1_weighs_frames_by_their_pixels():
    gt = np.zeros((10, 10), np.uint8)
    gt[:, :5] = 1
    pred = np.zeros((10, 10), np.uint8)
    pred[:, 3:8] = 255
    speck = np.zeros((10, 10), np.uint8)
    speck[0, 0] = 255
    counts = pixel_counts(pred, gt) + pixel_counts(speck, np.zeros_like(gt))
    assert tuple(counts) == (20.0, 31.0, 30.0)
    assert pooled_f1(counts) == pytest.approx(40 / 101)
    # the per-frame mean would score the speck frame 0 and halve the figure
    assert segmentation_scores(speck, np.zeros_like(gt))[2] == 0.0


def test_config_rejects_bad_values():
    with pytest.raises(ValueError):
        BackgroundConfig(learning_rate=0.0)
    with pytest.raises(ValueError):
        BackgroundConfig(interpolation="cubic")  # type: ignore[arg-type]


# ------------------------------------------------------------------ the fused warp against OpenCV
def _opencv_warped(model: BackgroundModel, frame: np.ndarray, h: np.ndarray) -> np.ndarray:
    """The model's stored mixture carried into the current frame the straightforward way.

    cv2.warpPerspective of each 4-channel group (replicated border, the interpolation the model
    picks), then the thesis's initialisation of newly exposed pixels (dominant mean := pixel, its
    σ² := the largest gathered σ²) — what the fused kernel does per pixel.
    """
    g, _ = model._snap(h)
    g = g / g[2, 2]
    lin0, lin_rest = model._interpolations(g)
    k = model.config.n_components
    hh, ww = model.height_px, model.width_px
    src = model._model.astype(np.float32)  # halves widen exactly; OpenCV warps float32
    out = np.empty_like(src)
    for o in range(0, src.shape[2], 4):
        lin = lin0 if o == 0 else lin_rest  # the weights and the age like components 1..K-1
        flags = (cv2.INTER_LINEAR if lin else cv2.INTER_NEAREST) | cv2.WARP_INVERSE_MAP
        out[..., o:o + 4] = cv2.warpPerspective(np.ascontiguousarray(src[..., o:o + 4]), g, (ww, hh),
                                                flags=flags, borderMode=cv2.BORDER_REPLICATE)
    ys, xs = np.mgrid[0:hh, 0:ww].astype(np.float64)
    p = g @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    sx, sy = (p[0] / p[2]).reshape(hh, ww), (p[1] / p[2]).reshape(hh, ww)
    new = ~((sx >= -0.5) & (sx < ww - 0.5) & (sy >= -0.5) & (sy < hh - 0.5))
    out[new, 3] = out[new][:, 3:4 * k:4].max(axis=1)
    out[new, 0:3] = frame[new]
    # the kernel gives a pixel it initialises no start-up rate in that update; so old an age
    # gives the reference's identity update none either (1/1025 is below any α/w here)
    out[new, 5 * k] = AGE_CAP
    return out


@pytest.mark.parametrize("interpolation, n_components",
                         [("nearest", 3), ("auto", 3), ("nearest", 2), ("auto", 4), ("linear", 3)])
def test_fused_warp_matches_opencv_reference(interpolation, n_components):
    """Each frame, a model warped by OpenCV and then updated under the identity (an exact copy for
    the kernel) must classify and learn like the fused kernel warping by the real map: translation,
    yaw and a small projective term, newly exposed borders included."""
    cfg = BackgroundConfig(interpolation=interpolation, n_components=n_components, compensate_gain=False)
    seq = synthetic_sequence(WORLD, n_frames=10, size_px=(96, 80), velocity_px=(2.3, -1.6), yaw_rate_rad=0.01)
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [2e-5, -3e-5, 1.0]])
    model = BackgroundModel(80, 96, cfg)
    checked = 0
    for k, frame in enumerate(seq.frames):
        h = None if seq.prev_from_cur[k] is None else seq.prev_from_cur[k] @ tilt
        if model.frames_seen == 0 or h is None:
            model.update(frame, h)
            continue
        ref = BackgroundModel(80, 96, cfg)
        ref.update(frame, None)                      # frames_seen = 1, offset 0: identity = copy
        ref._model[...] = _opencv_warped(model, frame, h)  # ages included: the same start-up rates
        ref_mask = ref.update(frame, np.eye(3))
        mask = model.update(frame, h)
        assert np.mean(mask != ref_mask) <= 0.001, (k, np.mean(mask != ref_mask))
        dm = np.abs(model.means - ref.means)
        if interpolation == "nearest":
            assert dm.max() < 1e-3, (k, dm.max())
        else:
            # OpenCV may quantise its bilinear weights, and its warped model is rounded to halves
            # before the update, the kernel's once after: the nearest components must still
            # agree to one half-precision step (2**-10 relative), except where that difference
            # in the dominant tipped its match (then the pixel takes the other branch; as many
            # as the masks may differ in)
            ulp = np.abs(ref.means[1:]) * 2.0**-10 + 1e-3
            off = np.mean((dm[1:] > ulp).any(axis=(0, 1)))
            assert np.percentile(dm[0], 99) < 0.5 and off <= 0.001, (k, np.percentile(dm[0], 99), off)
        assert np.mean(np.abs(model.weights - ref.weights).max(axis=0) >= 2e-3) <= 0.001
        checked += 1
    assert checked == len(seq.frames) - 1


@pytest.mark.parametrize("offset_px", [float("nan"), 1e300, -1e300])
def test_a_map_whose_sources_are_not_finite_or_far_off_exposes_every_pixel(offset_px):
    """The kernel's row loop clamps each source position before it builds the int32 offsets of
    its taps (`_taps`): a degenerate map (NaN) or one that puts every source far outside the
    previous frame must read inside the model and initialise every pixel from the frame, as a
    newly exposed one: no foreground, the dominant means the frame's pixels."""
    rng = np.random.default_rng(11)
    first = rng.integers(0, 256, (40, 48, 3), dtype=np.uint8)
    frame = rng.integers(0, 256, (40, 48, 3), dtype=np.uint8)
    model = BackgroundModel(40, 48, BackgroundConfig(compensate_gain=False))
    model.update(first, None)
    mask = model.update(frame, np.array([[1.0, 0.0, offset_px], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    assert not mask.any()
    dominant = model.means[0].transpose(1, 2, 0)
    assert np.array_equal(dominant, frame.astype(np.float32))
    assert np.isfinite(model.variances).all() and np.isfinite(model.weights).all()


def test_fused_update_is_deterministic_and_hold_keeps_model():
    seq = synthetic_sequence(WORLD, n_frames=12, size_px=(96, 80), velocity_px=(1.3, 0.7), yaw_rate_rad=0.006)
    runs = []
    for _ in range(2):
        model = BackgroundModel(80, 96)
        masks = [model.update(f, seq.prev_from_cur[k], hold=(k == 8)) for k, f in enumerate(seq.frames)]
        runs.append((masks, model.means, model.weights))
    assert all(np.array_equal(a, b) for a, b in zip(runs[0][0], runs[1][0]))
    assert np.array_equal(runs[0][1], runs[1][1]) and np.array_equal(runs[0][2], runs[1][2])
    model = BackgroundModel(80, 96)
    for k in range(5):
        model.update(seq.frames[k], seq.prev_from_cur[k])
    before = (model.means, model.variances, model.weights)
    model.update(seq.frames[5], seq.prev_from_cur[5], hold=True)
    after = (model.means, model.variances, model.weights)
    assert all(np.array_equal(a, b) for a, b in zip(before, after))


@numba.njit(cache=False)
def _blend(flat, offs, w):
    out = np.empty((offs.shape[0], 4), np.float32)
    for j in range(offs.shape[0]):
        q = bilinear4h(flat, offs[j, 0], offs[j, 1], offs[j, 2], offs[j, 3], w[j, 0], w[j, 1], w[j, 2], w[j, 3])
        out[j, 0], out[j, 1], out[j, 2], out[j, 3] = q
    return out


def test_vector_bilinear_is_bit_for_bit_the_scalar_expression():
    rng = np.random.default_rng(5)
    halves = rng.uniform(0, 255, 4096).astype(np.float16)
    offs = rng.integers(0, 4096 - 4, (500, 4))
    w = rng.random((500, 4)).astype(np.float32)
    taps = halves.astype(np.float32)[offs[:, :, None] + np.arange(4)]  # (500, 4 taps, 4 lanes)
    flat = halves.view(np.uint16)
    a = [w[:, j, None] for j in range(4)]
    expected = a[0] * taps[:, 0] + a[1] * taps[:, 1] + a[2] * taps[:, 2] + a[3] * taps[:, 3]
    assert np.array_equal(_blend(flat, offs, w), expected)


def test_warm_up_compiles_every_kernel_a_flight_uses():
    # a kernel compiled on its first real frame stalls the live service for seconds
    from onboard.core import background as bg

    bg.warm_up()
    kernels = [bg._EVERY_FRAME[False], bg._EVERY_FRAME[True], bg._fused_generic, bg._grid_gain]
    before = [len(k.signatures) for k in kernels]
    assert all(n >= 1 for n in before), before
    seq = synthetic_sequence(WORLD, n_frames=4, size_px=(96, 80), velocity_px=(1.3, 0.4),
                             yaw_rate_rad=0.01, n_walkers=1)
    model = BackgroundModel(80, 96)
    for k, frame in enumerate(seq.frames):
        model.update(frame, seq.prev_from_cur[k], hold=(k == 2))
    model.update((seq.frames[3] * 0.7).astype(np.uint8), seq.prev_from_cur[1])  # brightness step
    assert [len(k.signatures) for k in kernels] == before


def test_the_plain_float_helpers_are_numpys_round_and_allclose():
    # `_snap` and `_interpolations` work on plain floats (cheaper than numpy calls on 2-vectors,
    # run cold after the kernel); these must give numpy's answers, edge cases included
    from onboard.core.background import _near_whole, _round_even

    values = [0.0, -0.0, 0.5, 1.5, 2.5, -0.5, -1.5, 0.05, 0.0500001, 0.95, 3.0499999, 3.05,
              1e6 + 0.05, 1e6 + 0.06, 2.0**53 + 2.0, -7.25, np.nan, np.inf, -np.inf]
    for v in values:
        rounded = np.round(np.float64(v))
        assert np.array_equal(_round_even(v), rounded, equal_nan=True), v
        assert _near_whole(v) == bool(np.allclose(v, rounded, atol=0.05)), v
