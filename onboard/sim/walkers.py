"""Pedestrians seen from above: walks in ground coordinates, footprints drawn with exact truth.

Theory of operation
-------------------
Each pedestrian is a flat footprint on the ground plane: an ellipse (as a 32-gon) about 0.5 m
across the shoulders and 0.3 m front to back, with a head disc, in its own shirt/hair colours.  It
walks at <= 2.5 m/s with a smoothly turning heading (heading rate and speed are Ornstein–Uhlenbeck
processes), steering back towards the camera's nadir when it strays too far so that it stays in view
in long hovers.  One distractor (id 1) is dressed exactly like the target (id 0).

A footprint is drawn into a frame after the ground warp by mapping its polygon through the frame's
ground->image homography: a pixel belongs to it when its *centre* lies inside the projected convex
polygon, and that very set is the object's mask.  The ground-truth box is the axis-aligned box of the
projected polygon (so after a 90° yaw a 24x14 px box becomes 14x24), clipped to the image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from onboard.core.geometry import apply_homography

MAX_SPEED_M_S = 2.5
WALK_RATE_HZ = 50.0
N_VERTICES = 32

PALETTE_BGR: tuple[tuple[int, int, int], ...] = (
    (40, 40, 200),  # red
    (200, 90, 30),  # blue
    (30, 200, 230),  # yellow
    (240, 240, 240),  # white
    (40, 40, 40),  # black
    (180, 60, 160),  # purple
    (60, 160, 60),  # green
    (20, 120, 240),  # orange
)
HAIR_BGR: tuple[tuple[int, int, int], ...] = ((20, 25, 30), (40, 70, 110), (60, 60, 60), (120, 170, 200))


@dataclass(frozen=True, slots=True, eq=False)
class Walker:
    """One pedestrian's true walk (sampled at WALK_RATE_HZ over the trajectory's time span)."""

    id: int
    t_s: np.ndarray
    north_m: np.ndarray
    east_m: np.ndarray
    heading_rad: np.ndarray  # unwrapped, clockwise from north (direction of walking)
    shoulder_m: float
    depth_m: float
    shirt_bgr: tuple[int, int, int]
    hair_bgr: tuple[int, int, int]

    def state(self, t_s: float) -> tuple[float, float, float]:
        return (float(np.interp(t_s, self.t_s, self.north_m)),
                float(np.interp(t_s, self.t_s, self.east_m)),
                float(np.interp(t_s, self.t_s, self.heading_rad)))

    def footprint_ground(self, t_s: float) -> np.ndarray:
        """(N_VERTICES, 2) polygon in ground (north, east) metres."""
        n, e, th = self.state(t_s)
        phi = np.linspace(0.0, 2 * math.pi, N_VERTICES, endpoint=False)
        across = 0.5 * self.shoulder_m * np.cos(phi)
        along = 0.5 * self.depth_m * np.sin(phi)
        fwd = np.array([math.cos(th), math.sin(th)])
        right = np.array([-math.sin(th), math.cos(th)])
        return np.array([n, e]) + across[:, None] * right + along[:, None] * fwd


def simulate_walkers(
    rng: np.random.Generator,
    t_span_s: tuple[float, float],
    nadir_at,
    n_distractors: int,
    anchor_t_s: float = 0.0,
) -> list[Walker]:
    """Target (id 0) near the nadir at `anchor_t_s` plus distractors a few metres away.

    `nadir_at(t_s) -> (north, east)` is the camera's ground point; anchoring at mid-flight keeps the
    target in view longest when the vehicle moves.
    """
    t = np.arange(t_span_s[0], t_span_s[1], 1.0 / WALK_RATE_HZ)
    t0_idx = int(np.argmin(np.abs(t - anchor_t_s)))
    target_shirt = PALETTE_BGR[int(rng.integers(len(PALETTE_BGR)))]
    target_hair = HAIR_BGR[int(rng.integers(len(HAIR_BGR)))]
    walkers = []
    for wid in range(1 + n_distractors):
        if wid <= 1:  # id 1 is dressed like the target
            shirt, hair = target_shirt, target_hair
        else:
            shirt = PALETTE_BGR[int(rng.integers(len(PALETTE_BGR)))]
            hair = HAIR_BGR[int(rng.integers(len(HAIR_BGR)))]
        r0 = rng.uniform(0.3, 1.5) if wid == 0 else rng.uniform(2.0, 4.5)
        keep_m = 3.0 if wid == 0 else 5.0
        a0 = rng.uniform(0, 2 * math.pi)
        north, east, heading = _walk(rng, t, t0_idx, nadir_at, r0, a0, keep_m)
        walkers.append(Walker(
            id=wid, t_s=t, north_m=north, east_m=east, heading_rad=heading,
            shoulder_m=float(rng.uniform(0.45, 0.55)), depth_m=float(rng.uniform(0.26, 0.32)),
            shirt_bgr=shirt, hair_bgr=hair))
    return walkers


def _walk(rng, t, t0_idx, nadir_at, r0_m, a0_rad, keep_m):
    dt = 1.0 / WALK_RATE_HZ
    n_steps = len(t)
    mean_speed = rng.uniform(0.7, 1.5)
    speed, rate = mean_speed, 0.0
    heading = rng.uniform(-math.pi, math.pi)
    north = np.empty(n_steps)
    east = np.empty(n_steps)
    head = np.empty(n_steps)
    nn0, ee0 = nadir_at(float(t[t0_idx]))
    pos = np.array([0.0, 0.0])
    for i in range(n_steps):
        north[i], east[i], head[i] = pos[0], pos[1], heading
        # Ornstein–Uhlenbeck heading rate (tau 1 s, sigma 0.6 rad/s) and speed (tau 2 s).
        rate += -rate * dt + 0.6 * math.sqrt(2 * dt) * rng.standard_normal()
        speed += -(speed - mean_speed) * dt / 2.0 + 0.2 * math.sqrt(dt) * rng.standard_normal()
        speed = min(max(speed, 0.0), MAX_SPEED_M_S)
        heading += rate * dt
        pos = pos + speed * dt * np.array([math.cos(heading), math.sin(heading)])
    # Place the walk so it passes r0 from the nadir at t = 0, then steer (second pass) to keep it
    # within keep_m of the nadir: the steering bends the heading and the path is re-integrated
    # with the same step lengths.
    steps = np.hypot(np.diff(north), np.diff(east))
    turns = np.diff(head)
    start = np.array([nn0 + r0_m * math.cos(a0_rad), ee0 + r0_m * math.sin(a0_rad)])
    pos = start - np.array([north[t0_idx] - north[0], east[t0_idx] - east[0]])
    hd = float(head[0])
    bias = 0.0
    heading_out = np.empty(n_steps)
    for i in range(n_steps):
        north[i], east[i], heading_out[i] = pos[0], pos[1], hd
        if i + 1 == n_steps:
            break
        to_nadir = np.asarray(nadir_at(float(t[i]))) - pos
        if float(np.hypot(*to_nadir)) > keep_m:
            want = math.atan2(to_nadir[1], to_nadir[0])
            err = (want - hd + math.pi) % (2 * math.pi) - math.pi
            bias = 1.2 * err * dt  # turn towards the nadir at 1.2 rad/s per rad of error
        else:
            bias *= 0.9
        hd = hd + float(turns[i]) + bias
        pos = pos + steps[i] * np.array([math.cos(hd), math.sin(hd)])
    return north, east, heading_out


def _ccw(poly: np.ndarray) -> np.ndarray:
    """Vertices in the order cv2.intersectConvexConvex expects (positive shoelace area)."""
    area2 = np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    return poly if area2 > 0 else poly[::-1]


@dataclass(frozen=True, slots=True)
class Drawn:
    """One object in one frame: its box (clipped to the image), visibility and pixel count."""

    box: tuple[float, float, float, float]
    visible: bool
    pixels: int


def draw_walker(
    image: np.ndarray, labels: np.ndarray, walker: Walker, t_s: float, img_from_ground: np.ndarray,
) -> Drawn:
    """Paint the footprint into `image` (HxWx3 float32) and its label (id+1) into `labels`."""
    h_img, w_img = labels.shape
    poly = apply_homography(img_from_ground, walker.footprint_ground(t_s))
    x0, y0 = poly.min(axis=0)
    x1, y1 = poly.max(axis=0)
    unclipped = (float(x0), float(y0), float(x1 - x0), float(y1 - y0))
    if x1 <= -0.5 or y1 <= -0.5 or x0 >= w_img - 0.5 or y0 >= h_img - 0.5:
        return Drawn(unclipped, False, 0)
    # The box of what is inside the image: the footprint clipped to the image's extent.
    frame_rect = np.array([[-0.5, -0.5], [w_img - 0.5, -0.5], [w_img - 0.5, h_img - 0.5], [-0.5, h_img - 0.5]],
                          dtype=np.float32)
    area, clipped = cv2.intersectConvexConvex(_ccw(poly).astype(np.float32), frame_rect)
    if clipped is None or area <= 0.0:
        return Drawn(unclipped, False, 0)
    clipped = clipped.reshape(-1, 2).astype(float)
    bx0, by0 = clipped.min(axis=0)
    bx1, by1 = clipped.max(axis=0)
    box = (float(bx0), float(by0), float(bx1 - bx0), float(by1 - by0))
    ix0, iy0 = int(math.ceil(bx0)), int(math.ceil(by0))
    ix1, iy1 = int(math.floor(bx1)), int(math.floor(by1))
    if ix1 < ix0 or iy1 < iy0:
        return Drawn(box, False, 0)
    ys, xs = np.mgrid[iy0:iy1 + 1, ix0:ix1 + 1]
    q = np.column_stack((xs.ravel(), ys.ravel())).astype(float)
    edges = np.roll(poly, -1, axis=0) - poly
    rel = q[:, None, :] - poly[None, :, :]
    cross = edges[None, :, 0] * rel[:, :, 1] - edges[None, :, 1] * rel[:, :, 0]
    orient = np.sign(np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1]))
    inside = np.all(cross * orient >= 0.0, axis=1)
    if not inside.any():
        return Drawn(box, False, 0)
    px, py = q[inside, 0].astype(int), q[inside, 1].astype(int)
    # Texture in the walker's own frame: shading towards the rim, a stripe, a head disc.
    ground = apply_homography(np.linalg.inv(img_from_ground), q[inside])
    n, e, th = walker.state(t_s)
    d = ground - np.array([n, e])
    across = (-d[:, 0] * math.sin(th) + d[:, 1] * math.cos(th)) / (0.5 * walker.shoulder_m)
    along = (d[:, 0] * math.cos(th) + d[:, 1] * math.sin(th)) / (0.5 * walker.depth_m)
    rim = np.clip(across**2 + along**2, 0.0, 1.0)
    shade = (1.0 - 0.35 * rim) * (1.0 + 0.12 * np.cos(across * 3.0 * math.pi))
    colour = np.asarray(walker.shirt_bgr, dtype=np.float32)[None, :] * shade[:, None].astype(np.float32)
    head = np.hypot(d[:, 0] - 0.03 * math.cos(th), d[:, 1] - 0.03 * math.sin(th)) < 0.105
    colour[head] = np.asarray(walker.hair_bgr, dtype=np.float32)
    image[py, px] = colour
    labels[py, px] = walker.id + 1
    return Drawn(box, True, int(inside.sum()))
