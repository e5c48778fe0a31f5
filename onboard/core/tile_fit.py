"""The near-identity correction that five tiles' shifts give (thesis Sec. 4.3.2, extended).

The thesis corrects only the telemetry's translation.  Each of `registration`'s tiles measures
the shift that remains at its place in the frame, so together they also measure the small
rotation, altitude-ratio scale and tilt (keystone) that one attitude sample's noise leaves.
This module fits those shifts (similarity + keystone, or the full homography when all five
agree), weighs a fit's change against its physical causes, and finds the one tile or the three
tiles to trust when a walker or a car pulls the others.  Points and shifts in current-frame
pixels; every fit C maps a current pixel p to about p + d.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from typing import Literal

import numpy as np

from .geometry import apply_homography

def fit_similarity(points: np.ndarray, shifts: np.ndarray, centre: np.ndarray, keystone: bool = True
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares C with C(p_i) ≈ p_i + d_i: a similarity about `centre` plus a keystone.

    -> (3×3 C normalised to C[2,2] = 1, residual per point in px).  The model is
    [[1+s, −r, tx], [r, 1+s, ty], [g, h, 1]] in coordinates centred on `centre` and scaled by it,
    fitted linearised (d ≈ s·u + r·J·u + t − u·(g·u_x + h·u_y)); the residuals are of the exact
    map.  Why the projective row: an attitude error δ about a horizontal axis is the rotation
    homography K·R(δ)·K⁻¹, which beyond its first-order shift bends the corners by about
    u_x·u_y·δ/f — 0.5 px at the corners of 512² for the 0.25° noise of one attitude sample.  A
    plain similarity cannot remove it (measured median ego error 0.32 px on a 512² transit,
    0.07 px with the keystone).  Four tiles give 8 equations for 6 unknowns: 2 to spare for the
    residual test.  ``keystone=False``: the similarity alone (g = h = 0), for three tiles.
    """
    model = "similarity" if keystone else "plain"
    solve, from_scaled, to_scaled, homogeneous, scale = _similarity_system(points, centre, model)
    s, r, tx, ty, *gh = (solve @ (shifts / scale).reshape(-1)).tolist()
    g, h = gh if keystone else (0.0, 0.0)
    scaled = np.array([[1.0 + s, -r, tx], [r, 1.0 + s, ty], [g, h, 1.0]])
    c = from_scaled @ scaled @ to_scaled
    c /= c[2, 2]
    q = homogeneous @ c.T
    resid = np.hypot(*(q[:, :2] / q[:, 2:3] - points - shifts).T)
    return c, resid


def fit_homography(points: np.ndarray, shifts: np.ndarray, centre: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares homography C with C(p_i) ≈ p_i + d_i (five or more points): `fit_similarity`
    plus the two affine terms it leaves out (an aspect change and a shear).

    Why: with the shifts exact (the true motion at the five tile centres of the Seneca transit),
    the similarity + keystone leaves 0.019 px median ego error, as large as the tiles' own
    measurement error; the homography leaves none.  Fitted linearised like `fit_similarity`,
    then once more on the exact map's residual (the linearisation drops products of the
    translation and the projective terms, ~0.01 px on a 3 px correction); C[2,2] = 1.  Five
    tiles give 10 equations for 8 unknowns: too few spare to find a wrong tile, so the caller
    decides which tiles agree with the similarity first.
    """
    solve, from_scaled, to_scaled, homogeneous, scale = _similarity_system(points, centre, "homography")
    c = np.eye(3)
    target = points + shifts
    for _ in range(2):
        q = homogeneous @ c.T
        residual = target - q[:, :2] / q[:, 2:3]
        a, b, d, e, tx, ty, g, h = (solve @ (residual / scale).reshape(-1)).tolist()
        scaled = np.array([[1.0 + a, b, tx], [d, 1.0 + e, ty], [g, h, 1.0]])
        step = from_scaled @ scaled @ to_scaled
        # the correction is fitted at p_i rather than at C(p_i): off by its own gradient times
        # the shift, second order
        c = step @ c
        c /= c[2, 2]
    q = homogeneous @ c.T
    resid = np.hypot(*(q[:, :2] / q[:, 2:3] - target).T)
    return c, resid


_SYSTEMS: dict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]] = {}


def _similarity_system(points: np.ndarray, centre: np.ndarray,
                       model: Literal["plain", "similarity", "homography"] = "similarity"
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The parts of `fit_similarity` that depend only on the tile geometry, cached.

    -> (lstsq's minimum-norm solution operator of the design matrix (4, 6 or 8 × 2n), from_scaled and
    to_scaled (3×3: scaled coordinates <-> pixels), the points made homogeneous (n × 3), scale).
    The operator is ``lstsq(a, I, rcond=None)``: lstsq's own solution and cutoff, applied to the
    shifts by one product — the same fit to rounding (~1e-16) without the design-matrix
    assembly and lstsq call per fit (~0.1 ms of the five-tile step).  Pure cache of
    deterministic arrays per geometry (one frame and tile size give six subsets); bounded anyway.
    """
    key = points.tobytes() + centre.tobytes() + model.encode()
    system = _SYSTEMS.get(key)
    if system is None:
        # one scale for both axes: scaling x and y differently would turn the similarity's
        # rotation into a shear on a non-square frame (measured: ~1 px fit residual on 752×480)
        scale = float(np.max(centre))
        u = (points - centre) / scale  # scaled: the columns have comparable size
        n = len(u)
        ones, zeros = np.ones(n), np.zeros(n)
        ux, uy = u[:, 0], u[:, 1]
        if model == "plain":  # s, r, tx, ty
            a = np.zeros((2 * n, 4))
            a[0::2] = np.c_[ux, -uy, ones, zeros]
            a[1::2] = np.c_[uy, ux, zeros, ones]
        elif model == "similarity":  # s, r, tx, ty, g, h
            a = np.zeros((2 * n, 6))
            a[0::2] = np.c_[ux, -uy, ones, zeros, -ux * ux, -ux * uy]
            a[1::2] = np.c_[uy, ux, zeros, ones, -ux * uy, -uy * uy]
        else:  # the 2×2 part's four terms, tx, ty, g, h
            a = np.zeros((2 * n, 8))
            a[0::2] = np.c_[ux, uy, zeros, zeros, ones, zeros, -ux * ux, -ux * uy]
            a[1::2] = np.c_[zeros, zeros, ux, uy, zeros, ones, -ux * uy, -uy * uy]
        solve, *_ = np.linalg.lstsq(a, np.eye(2 * n), rcond=None)
        to_scaled = np.array([[1.0 / scale, 0.0, -centre[0] / scale],
                              [0.0, 1.0 / scale, -centre[1] / scale], [0.0, 0.0, 1.0]])
        if len(_SYSTEMS) >= 256:
            _SYSTEMS.clear()
        parts = (solve, np.linalg.inv(to_scaled), to_scaled, np.c_[points, np.ones(n)])
        for part in parts:
            part.flags.writeable = False  # shared by every later fit of this geometry
        system = (*parts, scale)
        _SYSTEMS[key] = system
    return system


def at_centroids(c: np.ndarray, points: np.ndarray, shifts: np.ndarray, at: np.ndarray,
                  sub: np.ndarray, centre: np.ndarray, model: str) -> np.ndarray:
    """The `model` fit of the tiles `sub` again, each shift taken as measured at its tile's
    texture centroid (`points` + `at`, see `registration._register_crops`) rather than at the
    tile centre.

    The tiles are chosen, and `c` fitted, at the tile centres (whose fit systems are cached per
    frame geometry: the centroids move every frame, and an uncached system costs ~0.1 ms); `c`
    then carries each shift from its centroid q to its centre p, d + (C(p) − p) − (C(q) − q).
    What is left is C's own error carried over the offset: of second order, ~1e-3 px for the
    0.03 px that a 3 mrad yaw residual puts on a 10 px offset.
    """
    p = points[sub]
    q = p + at[sub]
    carried = shifts[sub] + (apply_homography(c, p) - p) - (apply_homography(c, q) - q)
    if model == "homography":
        return fit_homography(p, carried, centre)[0]
    return fit_similarity(p, carried, centre, keystone=model == "similarity")[0]


#: The four tiles left when tile i of five is left out (np.delete once, not per fit: it was a
#: third of `odd_tile`'s 0.2 ms, which runs on every frame of a real flight whose five tiles agree).
WITHOUT_TILE: tuple[np.ndarray, ...] = tuple(np.delete(np.arange(5), i) for i in range(5))
for _four in WITHOUT_TILE:
    _four.flags.writeable = False  # shared by every call
del _four


def odd_tile(points: np.ndarray, shifts: np.ndarray, centre: np.ndarray, resid: np.ndarray,
             gate_px: float = 0.25, odd_px: float = 0.5, agree_px: float = 0.1,
             lone_px: float = 0.25, contrast: float = 3.0) -> int | None:
    """The one of five tiles that the other four predict wrong, if any: by more than `odd_px`
    when `resid`, the five tiles' homography residual, exceeds `gate_px` somewhere (a true aspect
    or shear error leaves none, and a similarity through four tiles would mispredict the fifth);
    or, when `resid` exceeds `agree_px`, the only tile predicted more than `lone_px` wrong by four
    others that agree within `agree_px` and `contrast` times closer than any four that include it.

    A walker in a tile pulls its sub-pixel peak by a fraction of a pixel, less than the
    `max_tile_residual_px` that lets the five agree, and the least-squares fit spreads that over
    all five.  Predicted from the other four by the similarity + keystone, the tile stands out:
    over 475 frames of 9 synthetic flights the true tile error exceeded 0.25 px six times; the
    prediction error exceeded 0.5 px once, on that tile (0.64 px true; a Caliterra transit frame
    whose ego error it takes from 0.18 to 0.05 px), and nowhere else.

    The second test is for the walkers seen from 30 m and more: three 8×7 px walkers in the
    centre tile of a 752×480 transit over IMG_0474 (frames 29-36) pulled it by 0.2-0.5 px, its
    two weightings by only 0.05-0.07 px apart (`registration`'s suspect test needs 0.1) and the
    other four's prediction 0.2-0.48 px, under `odd_px`; the four corners agreed within 0.03 px.
    Over 502 frames of 8 transits, hovers and hover-yaws from 12 and 30 m, a lone tile predicted
    over 0.25 px off by four that agree within 0.1 px, on a frame whose five-tile residual exceeds
    0.1 px, was a tile more than 0.15 px off 48 times and never a good one.  The contrast is for
    real frames, whose tiles all disagree by a few tenths (parallax, lens, JPEG): by chance four
    of them agreed within 0.1 px on three pairs of cuav-2018-08-05 (mean MSSIM 0.5510 -> 0.5507),
    but only 1.2-2.8 times closer than the others, where one walker-pulled tile makes every four
    that include it agree 3.2-134 times worse (43 of those 48).
    """
    worst_resid = float(np.max(resid))
    if worst_resid <= min(gate_px, agree_px):
        return None
    errors, agreement = [], []
    for i, four in enumerate(WITHOUT_TILE):
        c, resid4 = fit_similarity(points[four], shifts[four], centre)
        x, y, z = (c @ np.array([points[i, 0], points[i, 1], 1.0])).tolist()
        errors.append(math.hypot(x / z - points[i, 0] - shifts[i, 0], y / z - points[i, 1] - shifts[i, 1]))
        agreement.append(float(np.max(resid4)))
    if worst_resid > gate_px:
        worst = int(np.argmax(errors))
        if errors[worst] > odd_px:
            return worst
    lone = [i for i in range(5) if errors[i] > lone_px and agreement[i] <= agree_px]
    if len(lone) != 1:
        return None
    others = [a for j, a in enumerate(agreement) if j != lone[0]]
    return lone[0] if min(others) >= contrast * agreement[lone[0]] else None


def turn_and_stretch(c: np.ndarray) -> float:
    """Largest term of the 2×2 part of the near-identity `c` (C[2,2] = 1) minus the identity:
    how far it turns or stretches a point per pixel from where it is measured."""
    (c00, c01, _), (c10, c11, _), _ = (c / c[2, 2]).tolist()
    return max(abs(c00 - 1.0), abs(c01), abs(c10), abs(c11 - 1.0))


def weighted_change(c: np.ndarray, centre: np.ndarray, yaw_allowance_rad: float = 0.0) -> float:
    """How far the near-identity `c` is from the identity, in units of the rotation limit: its
    rotation + shear terms as they are, its aspect change and keystone (g·centre ≈ δ·centre/f, the
    tilt it stands for) twice, its isotropic scale change 0.4×.

    Why the weights: each term has its own physical cause and size.  An altitude-ratio error is an
    isotropic scale change, and a barometer a few tenths of a metre off at 10 m is several percent:
    on ten synthetic transits (seed 6) one or two frames each needed 2.2-2.4 % and, capped at 2 %
    like the rest, fell back to the central crop (0.4-2.6 px median ego error; the tiles had them
    to 0.03 px).  A yaw error
    is a rotation, a tilt error a keystone of about δ·centre/f; an aspect change has no first-order
    cause.  Over 4871 frames of 99 synthetic flights the true correction's terms reached scale 0.022,
    rotation 0.011, keystone 0.0063, aspect 0.0045, shear 0.0052, while the fit that two walkers
    made up on a Caliterra frame (3.3 px ego error) had aspect 0.014 and keystone 0.018, inside a
    uniform 0.05 but not inside half of 0.02.  With the default 0.02: scale up to 5 %, rotation
    and shear 0.02, aspect and keystone 0.01.

    `yaw_allowance_rad` is taken off the rotation before it is weighed (the shear stays): a
    capture-time error turns a fast yaw into a yaw error in proportion
    (`registration.refine_translation`).  With none, max(|c01|, |c10|) = |rotation| + |shear| as
    before.
    """
    (c00, c01, _), (c10, c11, _), (c20, c21, _) = c.tolist()
    cx, cy = centre.tolist()
    scale = 0.5 * (c00 + c11) - 1.0
    aspect = 0.5 * (c00 - c11)
    rotation, shear = 0.5 * (c10 - c01), 0.5 * (c10 + c01)
    turn = max(0.0, abs(rotation) - yaw_allowance_rad) + abs(shear)
    return max(0.4 * abs(scale), turn,
               2.0 * abs(aspect), 2.0 * abs(c20 * cx), 2.0 * abs(c21 * cy))


def three_tiles(points, shifts, ratios, used, centre, explains, tol_px
                 ) -> tuple[float, np.ndarray, float, np.ndarray, str] | None:
    """(worst residual, C, weakest peak ratio, the three tiles, C's model) of the three used
    tiles that a plain similarity explains best, or None when none do or two such triples
    disagree at the frame centre (by more than `tol_px`: nothing says which is the ground).

    Only a triple that fits nearly as well as the best (worst residual within 3× the best's, or
    0.25 px) can contradict it.  Measured on a 752×480 transit (seed 3) with walkers in the
    centre and one corner tile: the three ground tiles fit to 0.09 px, a triple with a walker in
    it to 0.71 px, inside the 0.75 px tolerance, so the frame fell back to the central crop, which
    followed the centre walker: 4.9 px median ego error against the telemetry's 1.7 (the same
    frame on three grounds, and a second one on Caliterra).  Two chance alignments of walkers
    that fit to a few hundredths of a pixel, as the ground does, are still refused.

    The plain similarity (two equations to spare) tells whether the three agree; C is then their
    similarity + keystone, which three tiles determine exactly unless they lie on a line (a
    diagonal through the centre).  Measured on the two Caliterra frames of
    `registration._similarity_step`: median ego error 0.35 / 0.52 px with the plain similarity,
    0.065 / 0.062 px with the keystone.
    """
    found = []
    for sub in itertools.combinations(used.tolist(), 3):
        sub = np.array(sub)
        fit = fit_similarity(points[sub], shifts[sub], centre, keystone=False)
        if explains(fit):
            found.append((float(np.max(fit[1])), fit[0], float(ratios[sub].min()), sub))
    if not found:
        return None
    best_worst = min(f[0] for f in found)
    found = [f for f in found if f[0] <= max(3.0 * best_worst, 0.25)]
    centre_h = np.array([*centre, 1.0])
    at_centre = [(c @ centre_h)[:2] / (c @ centre_h)[2] for _, c, _, _ in found]
    if max(float(np.hypot(*(a - at_centre[0]))) for a in at_centre) > tol_px:
        return None
    worst, c, ratio, sub = min(found, key=lambda f: f[0])
    model = "plain"
    (ax, ay), (bx, by), (cx, cy) = points[sub].tolist()
    spread = max(np.ptp(points[sub], axis=0))
    if abs((bx - ax) * (cy - ay) - (by - ay) * (cx - ax)) > 0.1 * spread**2:  # not on a line
        keyed = fit_similarity(points[sub], shifts[sub], centre)
        if explains(keyed):
            c, model = keyed[0], "similarity"
    return worst, c, ratio, sub, model


def subsets(used: np.ndarray) -> Iterator[np.ndarray]:
    """`used` itself, then (five tiles only) `used` without each tile in turn."""
    yield used
    if len(used) == 5:
        for i in range(5):
            yield np.delete(used, i)
