"""DFT translation refinement of the telemetry ego-motion and MSSIM (thesis Sec. 4.3.2, 4.4.3)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from skimage.metrics import structural_similarity

from onboard.baselines import synthetic_sequence, texture
from onboard.core.geometry import apply_homography
from onboard.core.types import Box
from onboard.core.registration import refine_translation, translation
from onboard.core.similarity import registration_mssim

from homographies import rotation_about_centre

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
SENECA = SHARED / "data" / "imagery" / "odm-seneca-IMG_0474.jpg"


def _pair(world, *, yaw=0.01, size=(320, 320)):
    seq = synthetic_sequence(world, n_frames=2, size_px=size, velocity_px=(4.0, 2.0),
                             yaw_rate_rad=yaw, n_walkers=1, noise_std=1.0)
    return seq.frames[0], seq.frames[1], seq.prev_from_cur[1]


def _seneca():
    if not SENECA.exists():
        pytest.skip(f"real imagery not found at {SENECA} (../shared/data absent)")
    img = cv2.imread(str(SENECA))
    return cv2.resize(img, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)[:700, :900]


def _residual_px(h_est, h_true, size=(320, 320)):
    pts = np.array([[x, y, 1.0] for x in (0, size[0] - 1) for y in (0, size[1] - 1)])
    a = pts @ h_est.T
    b = pts @ h_true.T
    return float(np.max(np.linalg.norm(a[:, :2] / a[:, 2:] - b[:, :2] / b[:, 2:], axis=1)))


@pytest.mark.parametrize("on", ["gradient", "colour"])
def test_recovers_known_gps_error(on):
    prev, cur, true = _pair(texture(800, 800, seed=5))
    tel = true @ translation(3.4, -2.1)   # GPS-like translation error
    assert _residual_px(tel, true) > 3.9
    ref = refine_translation(prev, cur, tel, bound_px=20.0, on=on)
    assert ref.accepted and ref.reason == "refined"
    assert _residual_px(ref.prev_from_cur, true) < 0.5
    assert registration_mssim(prev, cur, ref.prev_from_cur) > registration_mssim(prev, cur, tel) + 0.05


def test_error_beyond_bound_is_rejected_and_telemetry_kept():
    prev, cur, true = _pair(texture(800, 800, seed=6))
    tel = true @ translation(40.0, 0.0)
    ref = refine_translation(prev, cur, tel, bound_px=20.0)
    assert not ref.accepted and ref.reason == "beyond-bound" and ref.suspect
    assert abs(ref.shift_px[0] + 40.0) < 1.0   # measured, but not applied
    np.testing.assert_array_equal(ref.prev_from_cur, tel)


def test_glitch_without_overlap_is_suspect():
    prev, cur, true = _pair(texture(800, 800, seed=6))
    ref = refine_translation(prev, cur, true @ translation(900.0, 0.0), bound_px=20.0)
    assert not ref.accepted and ref.reason == "no-overlap" and ref.suspect


def test_gradient_survives_brightness_change():
    prev, cur, true = _pair(texture(800, 800, seed=7))
    cur = np.clip(cur.astype(np.float32) * 1.5 + 20, 0, 255).astype(np.uint8)
    tel = true @ translation(-2.6, 3.1)
    ref = refine_translation(prev, cur, tel, bound_px=20.0, on="gradient")
    assert ref.accepted and _residual_px(ref.prev_from_cur, true) < 0.5


def test_flat_image_is_not_refined():
    flat = np.full((200, 200, 3), 128, np.uint8)
    ref = refine_translation(flat, flat, np.eye(3), bound_px=20.0)
    assert not ref.accepted and ref.reason == "flat"


def test_seneca_poor_texture_refinement():
    world = _seneca()
    prev, cur, true = _pair(world)
    tel = true @ translation(3.4, 2.0)
    ref = refine_translation(prev, cur, tel, bound_px=25.0)
    assert ref.accepted and _residual_px(ref.prev_from_cur, true) < 0.5


def test_mssim_prefers_true_transform_and_ignores_border():
    prev, cur, true = _pair(texture(800, 800, seed=8))
    good = registration_mssim(prev, cur, true)
    bad = registration_mssim(prev, cur, true @ translation(2.0, 0.0))
    assert good > 0.9 and bad < good - 0.1
    assert np.isnan(registration_mssim(prev, cur, translation(5000.0, 0.0)))


def test_mssim_is_wang_et_al_s_over_whole_windows():
    # Table 4.3's MSSIM: an 11x11 Gaussian window (sigma 1.5), population statistics, and only
    # windows wholly inside the image. skimage's mean crops the same 5 px band at the border.
    rng = np.random.default_rng(3)
    prev = rng.integers(0, 256, (60, 90), dtype=np.uint8)
    cur = np.clip(prev + rng.normal(0.0, 25.0, prev.shape), 0, 255).astype(np.uint8)
    wang = structural_similarity(cur.astype(float), prev.astype(float), gaussian_weights=True,
                                 sigma=1.5, use_sample_covariance=False, data_range=255.0)
    assert registration_mssim(prev, cur, np.eye(3)) == pytest.approx(wang, abs=1e-12)
    uniform = structural_similarity(cur.astype(float), prev.astype(float), win_size=7,
                                    data_range=255.0)
    assert abs(wang - uniform) > 1e-3  # the two windows are told apart on this pair


def test_similarity_fit_removes_yaw_and_scale_error():
    # yaw 3 mrad and altitude ratio 0.4 % off (attitude/altitude noise), plus a GPS shift
    prev, cur, true = _pair(texture(800, 800, seed=9), size=(448, 448))
    tel = true @ rotation_about_centre(0.003, 1.004, (448, 448)) @ translation(2.5, -1.5)
    thesis = refine_translation(prev, cur, tel, bound_px=20.0, fit="translation")
    ours = refine_translation(prev, cur, tel, bound_px=20.0)
    assert ours.accepted and ours.similarity and not thesis.similarity
    assert _residual_px(thesis.prev_from_cur, true, (448, 448)) > 0.8
    assert _residual_px(ours.prev_from_cur, true, (448, 448)) < 0.3


def test_similarity_fit_falls_back_to_translation_on_flat_corners():
    prev, cur, true = _pair(texture(800, 800, seed=9), size=(448, 448))
    prev, cur = prev.copy(), cur.copy()
    for img in (prev, cur):  # texture only in the middle: corner tiles are flat
        img[:120], img[-120:], img[:, :120], img[:, -120:] = 100, 100, 100, 100
    ref = refine_translation(prev, cur, true @ translation(2.0, 1.0), bound_px=20.0)
    assert ref.accepted and not ref.similarity
    assert _residual_px(ref.prev_from_cur, true, (448, 448)) < 0.5


def _tilt_homography(tilt_rad, focal_px, size):
    """K·R_x(δ)·K⁻¹: the image motion of an attitude error δ about the camera's x axis."""
    c = np.array([(size[0] - 1) / 2.0, (size[1] - 1) / 2.0])
    k = np.array([[focal_px, 0.0, c[0]], [0.0, focal_px, c[1]], [0.0, 0.0, 1.0]])
    ca, sa = np.cos(tilt_rad), np.sin(tilt_rad)
    r = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
    return k @ r @ np.linalg.inv(k)


def test_tile_fit_removes_the_keystone_of_a_tilt_error():
    # a 0.4° roll/pitch error at 583 px focal length: ~4 px of shift plus ~0.8 px of corner bend
    # that no translation (nor similarity) can take out
    size = (448, 448)
    prev, cur, true = _pair(texture(800, 800, seed=9), size=size)
    tel = true @ _tilt_homography(np.radians(0.4), 583.0, size) @ translation(1.5, -1.0)
    thesis = refine_translation(prev, cur, tel, bound_px=20.0, fit="translation")
    ours = refine_translation(prev, cur, tel, bound_px=20.0)
    assert thesis.accepted and _residual_px(thesis.prev_from_cur, true, size) > 0.5
    assert ours.accepted and ours.similarity
    assert _residual_px(ours.prev_from_cur, true, size) < 0.3


def test_tile_fit_on_a_non_square_frame():
    # 640x400: the fit's coordinates must be scaled alike on both axes, else a yaw error looks
    # like a shear the model cannot explain and the fit is refused
    size = (640, 400)
    prev, cur, true = _pair(texture(800, 800, seed=9), size=size)
    tel = true @ rotation_about_centre(0.006, 1.003, size) @ translation(2.0, -1.0)
    ref = refine_translation(prev, cur, tel, bound_px=20.0)
    assert ref.accepted and ref.similarity
    assert _residual_px(ref.prev_from_cur, true, size) < 0.3


@pytest.mark.parametrize("size", [(256, 256), (160, 128)])
def test_a_small_frame_gets_smaller_tiles_not_the_translation_alone(size):
    # a small camera (a 160x128 or 320x256 thermal core, or a downscaled stream): three 96-px
    # tiles do not fit across it, and the translation alone leaves the yaw and altitude error
    # (0.4-0.5 px median on a 256² transit); tiles of a third of the short side take it out
    prev, cur, true = _pair(texture(800, 800, seed=9), size=size)
    tel = true @ rotation_about_centre(0.006, 1.004, size) @ translation(1.5, -1.0)
    thesis = refine_translation(prev, cur, tel, bound_px=20.0, fit="translation")
    ours = refine_translation(prev, cur, tel, bound_px=20.0)
    assert _residual_px(thesis.prev_from_cur, true, size) > 0.4
    assert ours.accepted and ours.similarity
    assert _residual_px(ours.prev_from_cur, true, size) < 0.15

def _pair_with_cars(cars, size=(448, 448)):
    """`_pair` at `size` with bright 40-px grid 'cars' at (y, x) in prev moving by (dy, dx)."""
    prev, cur, true = _pair(texture(800, 800, seed=9), size=size)
    prev, cur = prev.copy(), cur.copy()
    car = np.zeros((40, 40, 3), np.uint8)
    car[::8] = 255
    car[:, ::8] = 255
    for (y, x), (dy, dx) in cars:
        prev[y:y + 40, x:x + 40] = car
        cur[y + dy:y + dy + 40, x + dx:x + dx + 40] = car
    return prev, cur, true


def test_tile_fit_ignores_a_tile_with_a_moving_object():
    # a bright car crossing the top-right tile: its peak follows the car, 6 px off the ground's
    size = (448, 448)
    prev, cur, true = _pair_with_cars([((20, 360), (0, 6))], size)
    tel = true @ rotation_about_centre(0.003, 1.002, size) @ translation(2.0, 1.0)
    ref = refine_translation(prev, cur, tel, bound_px=20.0)
    assert ref.accepted and ref.similarity
    assert _residual_px(ref.prev_from_cur, true, size) < 0.3


@pytest.mark.parametrize("error", [
    translation(2.0, -1.5),                                    # the tiles settle it
    translation(60.0, -40.0),                                  # off the frame: replicated edges
    np.array([[0.998, -0.05, 6.0], [0.05, 0.998, -4.0], [2e-4, -1.5e-4, 1.0]]),  # perspective
])
@pytest.mark.parametrize("level", [0, 1])
def test_colour_frames_refine_exactly_as_their_grey(error, level):
    # a colour frame is converted to grey only where the crops and tiles read it: the result must
    # be that of the whole grey frames, bit for bit (a source box too small would read garbage)
    prev, cur, true = _pair(texture(800, 800, seed=5))
    tel = true @ error
    grey = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in (prev, cur)]
    for kw in ({}, {"on": "colour"}, {"crop_px": None, "fit": "translation"}):
        a = refine_translation(prev, cur, tel, bound_px=200.0, level=level, **kw)
        b = refine_translation(*grey, tel, bound_px=200.0, level=level, **kw)
        assert (a.reason, a.accepted, a.similarity) == (b.reason, b.accepted, b.similarity)
        np.testing.assert_array_equal(a.prev_from_cur, b.prev_from_cur)
        np.testing.assert_array_equal(a.shift_px, b.shift_px)
        # float32 sums whose rounding follows the buffers' alignment: equal to ~1e-6, not bit
        assert a.peak_ratio == pytest.approx(b.peak_ratio, rel=1e-5)


def test_sub_pixel_estimate_is_not_pulled_to_whole_pixels():
    # A GPS error of 2-3 px with every fraction of a pixel: whitened, the frequencies near Nyquist
    # (tied to each frame's own pixel grid) pull the sub-pixel peak to a whole pixel; the spectral
    # weight (band_cpp) keeps the estimate on the scene.
    size = (448, 448)
    prev, cur, true = _pair(texture(800, 800, seed=5), size=size)
    errors = {}
    for band in (None, 0.25):
        errors[band] = []
        for fraction in np.linspace(0.1, 0.9, 9):
            tel = true @ translation(2.0 + fraction, 1.0 - 0.7 * fraction)
            ref = refine_translation(prev, cur, tel, bound_px=20.0, band_cpp=band)
            assert ref.accepted and ref.similarity
            errors[band].append(_residual_px(ref.prev_from_cur, true, size))
    assert max(errors[0.25]) < 0.08 and np.mean(errors[0.25]) < 0.05
    assert np.mean(errors[0.25]) < 0.6 * np.mean(errors[None])


def test_five_agreeing_tiles_remove_an_aspect_and_shear_error():
    # the two affine terms a similarity + keystone cannot express: 0.3 % aspect, 0.2 % shear
    size = (448, 448)
    prev, cur, true = _pair(texture(800, 800, seed=9), size=size)
    c = (size[0] - 1) / 2.0
    skew = translation(c, c) @ np.array([[1.003, 0.002, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ translation(-c, -c)
    tel = true @ skew @ translation(1.5, -1.0)
    assert _residual_px(tel, true, size) > 2.0
    ref = refine_translation(prev, cur, tel, bound_px=20.0)
    assert ref.accepted and ref.similarity
    assert _residual_px(ref.prev_from_cur, true, size) < 0.1


@pytest.mark.parametrize("tilt_deg", [0.0, 0.3])
def test_three_tiles_settle_it_when_cars_cross_two(tilt_deg):
    # two cars, in the top-right and the centre tile: no four tiles agree, and the central crop
    # would follow the centre car; the three clean tiles still give the ground's motion, with the
    # keystone of an attitude error (three tiles off a line determine it)
    size = (448, 448)
    prev, cur, true = _pair_with_cars([((20, 360), (0, 6)), ((200, 200), (5, -4))], size)
    tel = (true @ rotation_about_centre(0.002, 1.001, size)
           @ _tilt_homography(np.radians(tilt_deg), 583.0, size) @ translation(2.0, 1.0))
    assert _residual_px(tel, true, size) > 2.5
    ref = refine_translation(prev, cur, tel, bound_px=20.0)
    assert ref.accepted and ref.similarity
    assert _residual_px(ref.prev_from_cur, true, size) < 0.1


@pytest.mark.parametrize("tilt_deg", [0.0, 0.3])
def test_tiles_keep_clear_of_where_things_moved_on_the_previous_frame(tilt_deg):
    # cars in the top-left and the centre tile of 640×480 (two walkers on a 30 fps transit): the
    # four tiles without the centre one fit a similarity + keystone within 0.75 px with the car
    # in, 2.4 px off at a corner; told where the cars were, the tiles slide off them
    from onboard.core.registration import boxes_in_current

    size = (640, 480)
    prev, cur, true = _pair_with_cars([((40, 40), (0, -3)), ((220, 300), (1, 1))], size)
    tel = (true @ rotation_about_centre(0.002, 1.001, size)
           @ _tilt_homography(np.radians(tilt_deg), 583.0, size) @ translation(2.0, 1.0))
    blind = refine_translation(prev, cur, tel, bound_px=20.0)
    assert _residual_px(blind.prev_from_cur, true, size) > 1.5
    # the previous frame's objects, as the engine has them, brought into this frame
    seen = [Box(40.0, 40.0, 40.0, 40.0), Box(300.0, 220.0, 40.0, 40.0)]
    ref = refine_translation(prev, cur, tel, bound_px=20.0, avoid=boxes_in_current(tel, seen))
    assert ref.accepted and ref.similarity
    assert _residual_px(ref.prev_from_cur, true, size) < 0.1


def test_a_tile_slides_inwards_off_a_box_and_stays_when_nothing_is_clear():
    from onboard.core.registration import _clear_of

    # top-left tile of 640×480 with a box on it: the nearest clear place inwards
    x, y = _clear_of((12, 12), 96, 640, 480, [(40.0, 40.0, 40.0, 40.0)], 12)
    assert (x, y) != (12, 12) and x >= 12 and y >= 12
    assert x >= 40 + 40 + 12 or y >= 40 + 40 + 12      # clear of the padded box
    assert _clear_of((12, 12), 96, 640, 480, [(400.0, 300.0, 40.0, 40.0)], 12) == (12, 12)
    assert _clear_of((12, 12), 96, 640, 480, [(0.0, 0.0, 640.0, 480.0)], 12) == (12, 12)
    # the centre tile may go either way; a corner never outwards past the frame
    cx, cy = _clear_of((272, 192), 96, 640, 480, [(300.0, 220.0, 40.0, 40.0)], 12)
    assert (cx, cy) != (272, 192) and 0 <= cx <= 544 and 0 <= cy <= 384


def test_boxes_are_brought_into_the_current_frame_by_the_motion():
    from onboard.core.registration import boxes_in_current

    # the camera moved 5 px right and 2 down: prev(u + (5, 2)) = cur(u), a box moves by (−5, −2)
    (x, y, w, h), = boxes_in_current(translation(5.0, 2.0), [Box(100.0, 50.0, 20.0, 30.0)])
    assert (x, y, w, h) == pytest.approx((95.0, 48.0, 20.0, 30.0))
    assert boxes_in_current(translation(5.0, 2.0), []) == []
    assert boxes_in_current(np.zeros((3, 3)), [Box(100.0, 50.0, 20.0, 30.0)]) == []


def test_a_fast_yaw_allows_a_larger_yaw_correction_and_gets_a_second_pass():
    # 0.15 rad per frame (the start of a fast-yaw hover) with a 0.03 rad telemetry yaw error, as
    # a capture-time error of a fifth of a frame gives: beyond the 0.02 cap on a still camera,
    # within it with a quarter of the frame's own yaw allowed; the first pass's tiles differ by
    # that rotation, which smears their peaks, so they are registered once more
    size = (448, 448)
    world = texture(800, 800, seed=9)
    prev, cur, true = _pair(world, yaw=0.15, size=size)
    tel = true @ rotation_about_centre(0.03, 1.0, size) @ translation(2.0, -1.0)
    ref = refine_translation(prev, cur, tel, bound_px=20.0)
    assert ref.accepted and ref.similarity
    assert _residual_px(ref.prev_from_cur, true, size) < 0.1     # one pass: 0.38 px
    prev, cur, true = _pair(world, yaw=0.0, size=size)
    tel = true @ rotation_about_centre(0.03, 1.0, size) @ translation(2.0, -1.0)
    assert not refine_translation(prev, cur, tel, bound_px=20.0).similarity  # the cap holds

def test_a_walker_in_one_tile_does_not_make_up_a_fit_on_a_snow_transit():
    # Seneca IMG_0478 752x480 transit flown at 5 cm/px, seed 3, frame 45: a walker in a
    # tile.  Half-whitened, that tile's estimate lets a fit with it pass (0.35 px median error);
    # the two weightings disagree on it (0.78 px), so it keeps its whitened estimate
    from onboard.core.geometry import apply_homography
    from onboard.segmentation_eval import fly_over, load_gt_ego, telemetry_sequence
    snow = SHARED / "data" / "imagery" / "odm-seneca-IMG_0478.jpg"
    if not snow.exists():
        pytest.skip(f"real imagery not found at {snow} (../shared/data absent)")
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        rec = fly_over(snow, Path(tmp) / "snow", m_per_px=0.05, rig="752x480", seed=3)
        seq = telemetry_sequence(rec)
        truth = load_gt_ego(rec)[seq.indices[45]]
    ref = refine_translation(seq.frames[44], seq.frames[45], seq.prev_from_cur[45],
                             bound_px=seq.bound_px[45])
    assert ref.accepted
    pts = np.array([[x, y] for x in np.linspace(0, 751, 5) for y in np.linspace(0, 479, 5)])
    err = np.linalg.norm(apply_homography(ref.prev_from_cur, pts) - apply_homography(truth, pts),
                         axis=1)
    assert float(np.median(err)) < 0.1


def test_a_small_walker_in_one_tile_is_left_out_when_the_other_four_agree(tmp_path):
    # Seneca IMG_0474 from 30 m, 512x512, seed 1: at frames 15, 18 and 19 a walker of ~70 px
    # (0.8 % of the centre tile) pulls that tile 0.25-0.66 px; the five-tile fit spread it to
    # 0.07-0.11 px median error.  Its two weightings differ by 0.12-0.29 px (the ground tiles'
    # by at most 0.04) and the other four agree within 0.05 px, so their fit is used
    from onboard.core.geometry import apply_homography
    from onboard.segmentation_eval import load_gt_ego, telemetry_sequence
    from onboard.sim import SimConfig, generate

    seneca = SHARED / "data" / "imagery" / "odm-seneca-IMG_0474.jpg"
    if not seneca.exists():
        pytest.skip(f"real imagery not found at {seneca} (../shared/data absent)")
    rec = tmp_path / "seneca30"
    generate(rec, SimConfig(scenario="transit", rig="512x512", seconds=6.0, seed=1, height_m=30.0,
                            imagery=seneca, texture_m_per_px=0.025))
    seq, gt = telemetry_sequence(rec), load_gt_ego(rec)
    pts = np.array([[x, y] for x in np.linspace(0, 511, 5) for y in np.linspace(0, 511, 5)])
    for k in (15, 18, 19):
        ref = refine_translation(seq.frames[k - 1], seq.frames[k], seq.prev_from_cur[k],
                                 bound_px=seq.bound_px[k])
        assert ref.accepted
        err = np.linalg.norm(apply_homography(ref.prev_from_cur, pts)
                             - apply_homography(gt[seq.indices[k]], pts), axis=1)
        assert float(np.median(err)) < 0.05, (k, float(np.median(err)))


def test_a_shift_is_measured_at_the_texture_centroid_and_carried_to_the_tile_centre():
    from onboard.core.registration import _register_crops
    from onboard.core.tile_fit import at_centroids, fit_homography
    # texture in the left third of a tile only: the shift is that of the left third
    rng = np.random.default_rng(5)
    img = np.full((200, 200), 128, np.uint8)
    img[50:146, 50:82] = rng.integers(0, 255, (96, 32), np.uint8)
    _, _, _, at, _ = _register_crops(img, img, np.eye(3), [(50, 50)], 96, 96, "gradient", 20, 0.25)
    assert -32 < at[0, 0] < -20 and abs(at[0, 1]) < 2  # the window weighs the middle more
    # shifts measured at the centroids of five tiles under a known homography: the fit at the
    # tile centres is off, carried to them it is exact
    points = np.array([[60.0, 60.0], [452.0, 60.0], [60.0, 452.0], [452.0, 452.0], [256.0, 256.0]])
    offsets = np.array([[-20.0, 8.0], [15.0, -12.0], [9.0, 18.0], [-14.0, -6.0], [11.0, 10.0]])
    centre = np.array([255.5, 255.5])
    h = np.array([[1.004, 0.006, -2.5], [-0.005, 0.997, 3.2], [2e-6, -3e-6, 1.0]])
    q = points + offsets
    shifts = apply_homography(h, q) - q
    c, _ = fit_homography(points, shifts, centre)
    at_centres = _residual_px(c, h, (512, 512))
    assert at_centres > 0.1
    carried = at_centroids(c, points, shifts, offsets, np.arange(5), centre, "homography")
    # carried by the fit's own, slightly wrong, C: the error left is C's error times the offset
    assert _residual_px(carried, h, (512, 512)) < 0.25 * at_centres
    again = at_centroids(carried, points, shifts, offsets, np.arange(5), centre, "homography")
    assert _residual_px(again, h, (512, 512)) < 0.005


@pytest.mark.parametrize("half_whiten, spread_px", [(False, 0.005), (True, 0.01)])
def test_the_warped_tile_is_read_at_whole_pixels_whatever_the_telemetry_fraction(half_whiten,
                                                                                  spread_px):
    from onboard.core.registration import _register_crops
    # the same frames registered against telemetry off by different fractions of a pixel: the
    # previous tile is read at whole pixels each time, so the measured motion is the same
    # (bilinear reads at a fraction would blur and move the tile by a fraction-dependent amount).
    # What is left comes from the pair's rotation within the corner tiles, which the
    # half-whitened weighting feels a little more (0.004 and 0.0065 px; the tiles' own noise on
    # the shared photos is 0.010-0.030 px)
    prev, cur, true = _pair(texture(800, 800, seed=5), size=(448, 448))
    origins = [(12, 12), (340, 12), (12, 340), (340, 340), (176, 176)]
    centres = np.array(origins, float) + 47.5
    measured = []
    for f in np.linspace(0.0, 0.9, 7):
        tel = true @ translation(2.0 + f, -1.0 + 0.5 * f)
        shifts, ratios, flat, _, _ = _register_crops(prev, cur, tel, origins, 96, 96, "gradient",
                                                     20, 0.25, half_whiten=half_whiten)
        assert not flat.any() and ratios.min() > 10
        # where each tile centre's match lies in the previous frame
        p = np.c_[centres + shifts, np.ones(5)] @ tel.T
        measured.append(p[:, :2] / p[:, 2:])
    spread = np.ptp(np.array(measured), axis=0)
    assert float(spread.max()) < spread_px


def test_gradient_magnitude_is_the_same_every_call():
    # cv2.magnitude (with IPP) is not, in the last bit: a replay must reproduce the flight
    from onboard.core.registration import gradient_magnitude
    g = np.random.default_rng(0).integers(0, 255, (96, 96), np.uint8)
    first = gradient_magnitude(g)
    assert all(np.array_equal(gradient_magnitude(g), first) for _ in range(200))
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=5)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=5)
    np.testing.assert_allclose(first, np.hypot(gx, gy), rtol=1e-6)


def test_an_altitude_error_of_a_few_percent_is_refined_by_the_tiles():
    # a barometer 0.23 m off at 10 m: a 2.3 % isotropic scale error, beyond the 2 % that
    # rotation, shear, aspect and keystone are held to
    size = (448, 448)
    prev, cur, true = _pair(texture(800, 800, seed=9), size=size)
    tel = true @ rotation_about_centre(0.002, 1.023, size) @ translation(1.5, -1.0)
    assert _residual_px(tel, true, size) > 9.0
    ref = refine_translation(prev, cur, tel, bound_px=20.0)
    assert ref.accepted and ref.similarity
    # one pass of tiles that differ by 2 px of scale across their 96 px: 0.18 px at the corners
    # (the central crop's translation alone, which a uniform 2 % cap fell back to: 7.4 px)
    assert _residual_px(ref.prev_from_cur, true, size) < 0.25


@pytest.mark.parametrize("velocity", [(3.0, 100.0), (-95.0, 5.0)])
def test_tiles_move_in_where_fast_flight_leaves_their_ground_out_of_the_previous_frame(velocity):
    from onboard.baselines import synthetic_sequence
    from onboard.core.registration import _inside_previous
    # ~100 px per frame: a corner tile's ground was mostly outside the previous frame
    size = (448, 448)
    seq = synthetic_sequence(texture(1200, 1200, seed=9), n_frames=2, size_px=size,
                             velocity_px=velocity, yaw_rate_rad=0.01, n_walkers=1, noise_std=1.0)
    prev, cur, true = seq.frames[0], seq.frames[1], seq.prev_from_cur[1]
    tel = true @ rotation_about_centre(0.003, 1.004, size) @ translation(2.0, 1.5)
    corners = [(12, 12), (340, 12), (12, 340), (340, 340)]
    moved = [_inside_previous(tel, o, 96, 448, 448, 448, 448) for o in corners]
    assert sum(m != o for m, o in zip(moved, corners)) == 2     # the two on the leading edge
    assert _inside_previous(tel, (176, 176), 96, 448, 448, 448, 448) == (176, 176)
    ref = refine_translation(prev, cur, tel, bound_px=20.0)
    assert ref.accepted and ref.similarity
    assert _residual_px(ref.prev_from_cur, true, size) < 0.1   # tiles left in place: 1.07 / 0.15
