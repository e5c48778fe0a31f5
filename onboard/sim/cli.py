"""`onboard sim OUT …`: write a synthetic flight (recording layout + gt/), print one line on it
and the commands that score it."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from onboard.errors import UserError

from .config import DEFAULT_TEXTURE_M_PER_PX, MAX_DISTRACTORS, RIGS, SCENARIOS, VIDEO_CODECS, SimConfig

def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "sim", help="write a synthetic flight with exact ground truth",
        description="Synthetic flight: virtual nadir camera over imagery along a trajectory, MAVLink "
                    "telemetry with realistic rates/errors/clocks, pedestrians, and gt/ (boxes, ego, "
                    "masks, meta) — in the external-recording layout that `onboard replay` reads.")
    p.add_argument("out", type=Path, help="output folder (created; must be empty unless --overwrite)")
    p.add_argument("--scenario", choices=SCENARIOS, default="hover-yaw")
    p.add_argument("--rig", choices=tuple(RIGS), default="752x480")
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--imagery", type=Path, help="ground texture image (default: bundled CC0 crop)")
    p.add_argument("--texture-m-per-px", type=float, default=DEFAULT_TEXTURE_M_PER_PX,
                   help=f"metres of ground per texture pixel (default {DEFAULT_TEXTURE_M_PER_PX})")
    p.add_argument("--height-m", type=float, default=12.0, help="flight height above ground")
    p.add_argument("--mount-yaw-deg", type=float, default=0.0,
                   help="image-up direction, clockwise from vehicle forward (0 or 180 typical)")
    p.add_argument("--png", action="store_true", help="write frames/NNNNNN.png instead of video.avi")
    p.add_argument("--codec", choices=VIDEO_CODECS, default="FFV1",
                   help="video codec (FFV1 lossless, MJPG smaller and lossy)")
    p.add_argument("--gps-only", action="store_true", help="omit GLOBAL_POSITION_INT")
    p.add_argument("--brightness-change", type=float, default=0.0,
                   help="relative gain change over the flight (0.2: ends 20%% brighter)")
    p.add_argument("--distractors", type=int, default=3,
                   help=f"pedestrians besides the target (0 to {MAX_DISTRACTORS})")
    p.add_argument("--log", type=Path, help="ArduCopter dataflash log for --scenario log")
    p.add_argument("--log-start-s", type=float, default=18.0,
                   help="segment start in seconds after take-off (--scenario log)")
    p.add_argument("--overwrite", action="store_true", help="replace a previous flight in OUT")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .flight import generate, remove_flight

    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise UserError(f"output {out} exists and is not a folder")
    if args.imagery is not None and not args.imagery.is_file():
        raise UserError(f"imagery not found: {args.imagery}")
    try:  # before --overwrite removes the previous flight: a typo must not cost it
        config = SimConfig(
            scenario=args.scenario, rig=args.rig, seconds=args.seconds, seed=args.seed,
            imagery=args.imagery, texture_m_per_px=args.texture_m_per_px, height_m=args.height_m,
            mount_yaw_deg=args.mount_yaw_deg, png=args.png, video_codec=args.codec,
            gps_only=args.gps_only, brightness_change=args.brightness_change,
            n_distractors=args.distractors, log_path=args.log, log_start_s=args.log_start_s)
    except ValueError as exc:
        raise UserError(as_flags(str(exc))) from None
    replaced = False
    if out.is_dir() and any(out.iterdir()):
        if not args.overwrite:
            raise UserError(f"output folder {out} is not empty (use --overwrite to replace a flight)")
        remove_flight(out)
        replaced = True
    try:
        summary = generate(out, config)
    except ValueError as exc:
        raise UserError(as_flags(str(exc))) from exc
    except UserError as exc:  # a failed write: the previous flight is not there to fall back on
        if replaced:
            raise UserError(f"{exc} (--overwrite had removed the previous flight)") from None
        raise
    print(summary.line())
    rec, res, masks = (shlex.quote(str(p)) for p in (out, out / "results.jsonl", out / "masks"))
    if summary.n_frames > SEGMENTATION_WARMUP_FRAMES:
        print(f"next: `onboard replay {rec} --roi gt --masks {masks} --out {res}`, "
              f"then `onboard eval {rec} {res} --masks {masks}`")
    else:  # eval scores masks after its warm-up only: on this flight, nothing
        print(f"next: `onboard replay {rec} --roi gt --out {res}`, then `onboard eval {rec} {res}` "
              f"(masks are scored after a {SEGMENTATION_WARMUP_FRAMES}-frame warm-up: fly longer "
              f"for them)")
    return 0


#: `onboard eval --masks` scores the frames after this many (segmentation_eval's default)
SEGMENTATION_WARMUP_FRAMES = 30

# SimConfig's fields by the flags that set them, for its messages
_FLAGS = {"texture_m_per_px": "--texture-m-per-px", "height_m": "--height-m",
          "n_distractors": "--distractors", "brightness_change": "--brightness-change",
          "seconds": "--seconds", "log_start_s": "--log-start-s", "log_path": "--log",
          "seed": "--seed"}


def as_flags(message: str) -> str:
    """SimConfig's message with the field it names as the flag the user typed (`onboard sim`'s
    flags; `onboard demo` shares --seconds and --seed)."""
    field, _, rest = message.partition(" ")
    return f"{_FLAGS[field]} {rest}" if field in _FLAGS else message
