"""`onboard run | check-config | replay | eval | sim | demo | bench | realcheck | faults`.

Each feature module registers its own verb (``add_parser(subparsers)``); this module only builds
the parser and turns a :class:`~onboard.errors.UserError` into one clear line and exit status 2
(75 for a refusal that may clear by itself: a MAVLink port another process holds).
"""

from __future__ import annotations

import argparse
import os
import re
import select
import sys
from pathlib import Path

from .errors import UserError, check_writable


def _replay_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "replay", help="run the pipeline over a recording folder or a flight MCAP",
        description="Replay an external recording (DESIGN.md layout) or an onboard MCAP log.",
    )
    p.add_argument("recording", type=Path, help="recording folder or FLIGHT.mcap")
    p.add_argument("--roi", help="target box X,Y,W,H in pixels of --roi-frame, or 'gt': the "
                                 "recording's ground-truth target box (gt/boxes.csv) at --roi-frame, "
                                 "by default where it first lies wholly in the image")
    p.add_argument("--roi-frame", type=int, default=None,
                   help="frame number the ROI refers to, as frames.csv or the log numbers it "
                        "(default: the first frame; with --roi gt, the first frame with the whole "
                        "target in view)")
    # The choices default to None so that a flag given at its default still counts on an MCAP
    # log, whose own record is what a replay without it runs (`engine_given`).
    p.add_argument("--ego", choices=("similarity", "attitude"), default=None,
                   help="ego-motion model: the thesis's similarity or the full-attitude homography "
                        "(default attitude; an MCAP log: as it was flown)")
    p.add_argument("--no-correction", action="store_true",
                   help="baseline: same tracker, search window not corrected by the ego-motion")
    p.add_argument("--attitude", choices=("fit", "slerp", "latest"), default=None,
                   help="attitude at the frame time: local fit over the samples around it (default; "
                        "an MCAP log: as it was flown), interpolated between the two nearest, or "
                        "the latest sample (the thesis)")
    p.add_argument("--attitude-rates", action=argparse.BooleanOptionalAction, default=None,
                   help="the local fit along ATTITUDE's body rates (default; an MCAP log: as it "
                        "was flown), or without them: a polynomial through the angles, slerp "
                        "between sparse samples")
    p.add_argument("--height", choices=("kalman", "latest"), default=None,
                   help="height at the frame time: each source's Kalman filter predicted to it "
                        "(default; an MCAP log: as it was flown), or interpolated with the latest "
                        "sample held (the thesis)")
    p.add_argument("--position", choices=("auto", "fused", "gps"), default=None,
                   help="position source (auto, the default: fused estimate, raw GPS as fallback; "
                        "an MCAP log: as it was flown)")
    p.add_argument("--smooth", action="store_true",
                   help="post-flight: feed the telemetry of the 2 s after each frame before it, "
                        "RTS-smooth position and height, fit the attitude across the frame time; "
                        "a recording's autopilot clock is mapped with the whole log")
    seg = p.add_mutually_exclusive_group()
    seg.add_argument("--segment", dest="segment", action="store_true", default=None,
                     help="run the background model (default; an MCAP log: as it was flown, on "
                          "the frames the live frame budget gave it; --no-budget: on every frame)")
    seg.add_argument("--no-segment", dest="segment", action="store_false", default=None,
                     help="skip the background model and its refinement")
    p.add_argument("--no-refine", action="store_true", help="telemetry-only ego-motion (no DFT)")
    p.add_argument("--no-budget", action="store_true",
                   help="an MCAP log: give every frame the full work (background model and its "
                        "registration) that the live frame budget may have skipped, the careful "
                        "post-flight pass; the results then differ from the live ones")
    p.add_argument("--time-offset-s", type=float, default=None, metavar="S",
                   help="a recording folder whose camera clock is not the tlog's: each frame's "
                        "capture time is frames.csv t_us + S seconds (tlog = camera + S, the "
                        "offset `onboard realcheck` reports); the results' t_us are the shifted "
                        "times")
    p.add_argument("--system-id", type=int, default=None, metavar="N",
                   help="a recording folder: take the telemetry of MAVLink system N (default: "
                        "the system that sent the most attitude/position messages)")
    p.add_argument("--masks", type=Path, metavar="DIR",
                   help="write foreground masks as DIR/NNNNNN.png (frame number), for the "
                   "frames the background model ran on; a frame without one says why in its status")
    p.add_argument("--out", type=Path, required=True, help="results.jsonl to write")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_replay)


def engine_config_from_args(args):
    from .core.engine import EngineConfig
    from .core.sync import SyncConfig

    engine, sync = EngineConfig(), SyncConfig()
    return EngineConfig(
        ego_mode=engine.ego_mode if args.ego is None else args.ego,
        correction=not args.no_correction,
        segment=engine.segment if args.segment is None else args.segment,
        refine=not args.no_refine,
        sync=SyncConfig(attitude=sync.attitude if args.attitude is None else args.attitude,
                        height=sync.height if args.height is None else args.height,
                        position_source=(sync.position_source if args.position is None
                                         else args.position),
                        smooth=args.smooth, attitude_rates=args.attitude_rates is not False),
    )


def engine_given(args) -> frozenset[str]:
    """The engine fields the command line set, as `EngineConfig` paths ("sync.height"): on an
    MCAP log these win even where they equal today's default (`--ego attitude` on a flight
    flown with similarity); the store-true flags can only differ from it, which already wins."""
    given = {"ego_mode": args.ego, "segment": args.segment, "sync.attitude": args.attitude,
             "sync.height": args.height, "sync.position_source": args.position}
    return frozenset(k for k, v in given.items() if v is not None)


def _roi_from_args(args):
    """(ROI box or None, the frame it refers to) from --roi and --roi-frame; a box taken from the
    ground truth is printed, so the run says which it was.

    ``--roi gt`` is what an analyst scoring a synthetic flight wants: the operator's pick that
    `onboard eval` assumes (`evaluate.operator_pick`) without copying four numbers out of
    gt/boxes.csv by hand.
    """
    from .replay import parse_roi

    frame = args.roi_frame  # None: the first frame replayed
    if args.roi is not None and not args.roi.strip():
        # an unset shell variable in a script: the replay ran with no target and said nothing
        raise UserError("--roi is empty: give X,Y,W,H (pixels) or gt")
    if args.roi is None or args.roi.strip().lower() != "gt":
        return (parse_roi(args.roi) if args.roi else None), frame
    if not args.recording.is_dir():
        raise UserError(f"--roi gt needs a recording folder with ground truth (gt/boxes.csv); "
                        f"{args.recording} is not one")
    from .evaluate import load_ground_truth, operator_pick

    if args.roi_frame is None:
        frame, box = operator_pick(args.recording)
    else:
        boxes = load_ground_truth(args.recording).boxes
        box = boxes.get(frame)
        if box is None:
            seen = (f"it is in view in frames {min(boxes)}..{max(boxes)}" if boxes
                    else "it is never in view")
            raise UserError(f"--roi gt: the target is not in view in frame {frame} of "
                            f"{args.recording / 'gt' / 'boxes.csv'} ({seen})")
    print(f"ROI from the ground truth: frame {frame}, {','.join(f'{v:g}' for v in box.as_list())}")
    return box, frame


def _recording_inputs(recording: Path) -> tuple[set[Path], list[Path]]:
    """(the files, the folders) that a replay of `recording` reads, resolved."""
    if recording.suffix == ".mcap" or not recording.is_dir():
        return {recording.resolve()}, []
    from .adapters.recording import CAMERA_TOML, FRAMES_CSV, FRAMES_DIR, TELEMETRY

    files = {(recording / name).resolve() for name in (CAMERA_TOML, FRAMES_CSV, TELEMETRY)}
    files |= {p.resolve() for p in recording.glob("video.*")}
    return files, [(recording / FRAMES_DIR).resolve(), (recording / "gt").resolve()]


def refuse_writing_over(recording: Path, out: Path, masks: Path | None) -> None:
    """UserError when the results or the masks would be written over what the replay reads.

    `--out` is replaced without a question (a results file is rewritten run after run), so
    `--out flight.mcap` turned a flight's log into 14 kB of JSON lines, and `--out
    flight/video.avi` its video; masks written into frames/ would replace its images."""
    files, folders = _recording_inputs(recording)
    target = out.resolve()
    inside = [f for f in folders if target == f or f in target.parents]
    if target in files or inside:
        raise UserError(f"--out {out} is {'in ' if inside else ''}the recording {recording} "
                        f"that the replay reads; write the results elsewhere")
    if out.suffix == ".mcap" and out.exists():
        raise UserError(f"--out {out} is an MCAP log: results are JSON lines (results.jsonl)")
    if masks is not None:
        where = masks.resolve()
        if where in files or any(where == f or f in where.parents for f in folders):
            raise UserError(f"--masks {masks} is in the recording {recording} that the replay "
                            f"reads; write the masks elsewhere")


def _run_replay(args) -> int:
    import math

    from .replay import ReplayOptions, ResultsFile, replay_recording

    roi, roi_frame = _roi_from_args(args)
    offset_s = args.time_offset_s
    if offset_s is not None and not math.isfinite(offset_s):
        raise UserError(f"--time-offset-s must be a finite number of seconds, got {offset_s}")
    if args.system_id is not None and not 1 <= args.system_id <= 255:
        raise UserError(f"--system-id must be a MAVLink system id 1..255, got {args.system_id}")
    options = ReplayOptions(
        roi=roi,
        roi_frame=roi_frame,
        engine=engine_config_from_args(args),
        engine_given=engine_given(args),
        attitude_rates=args.attitude_rates,
        time_offset_us=0 if offset_s is None else int(round(offset_s * 1e6)),
        system_id=args.system_id,
        ignore_budget=args.no_budget,
    )
    if args.masks is not None and args.segment is False:
        # it wrote no mask and said nothing: the masks are the background model's
        raise UserError("--masks needs the background model: drop --no-segment")
    if args.no_budget and args.segment is False:
        # nothing left for it to add: the budget only ever skips the background model's work
        raise UserError("--no-budget gives every frame the background model: drop --no-segment")
    # where the results and masks go is checked before the replay, which can take minutes
    refuse_writing_over(args.recording, args.out, args.masks)
    check_writable(args.out)
    if args.masks is not None:
        check_writable(args.masks / ".teletrack-write-check")
    progress = not args.no_progress and sys.stderr.isatty()
    notes: list[str] = []  # what the replay says of the recording as a whole, once it is done
    unsaid: list[OSError] = []  # a note's print that failed (stdout gone or full): raised after

    def note(text: str) -> None:
        # what is known before the first frame (which vehicle, the tlog's damage, the offset)
        # is said then: it came after a long replay, which the analyst had waited through.  A
        # print that fails must not end the replay, whose results would go with it
        if sink.count == 0 and not unsaid:
            try:
                print(text, flush=True)
                return
            except OSError as exc:
                unsaid.append(exc)
        notes.append(text)

    if args.recording.suffix == ".mcap":
        from .adapters.mcap_replay import replay_mcap_file as replay
    else:
        if not args.recording.is_dir():
            raise UserError(f"recording {args.recording} is not a folder (nor a .mcap file)")
        replay = replay_recording
    # each result's line (and mask) is written as it comes, to OUT.part, moved over --out when the
    # replay is done: the results were held until the end (~10 KB a frame, +0.9 GB an hour)
    with ResultsFile(args.out, masks=args.masks, make_folders=True) as sink:
        replay(args.recording, options, on_result=sink.add, progress=progress,
               on_note=note, keep_results=False)
    if unsaid:  # the results are in place: now `main` says why stdout took nothing
        raise unsaid[0]
    counts = f"{sink.degraded} degraded"
    if sink.skipped:
        shown = ", ".join(str(k) for k in sink.skipped_first) + (
            ", …" if sink.skipped > len(sink.skipped_first) else "")
        counts += f"; {sink.skipped} skipped, corrupt or an engine error: frame {shown}"
    print(f"{sink.count} frames -> {args.out} ({counts})")
    for note in notes:
        print(note)
    return 0


# Each verb's parser comes from its own module, imported only when that verb runs (or for the
# whole list): those modules load the numeric core, and `onboard run` should not wait for
# replay's, evaluation's and the fault suite's imports (~1.5 s on the 2-core VM) before its link
# says hello.
_VERBS: tuple[tuple[tuple[str, ...], str], ...] = (
    (("run", "check-config"), "onboard.service_cli"),
    (("replay",), "onboard.cli"),
    (("eval",), "onboard.evaluate"),
    (("sim",), "onboard.sim.cli"),
    (("demo",), "onboard.demo"),
    (("bench",), "onboard.bench"),
    (("realcheck",), "onboard.realdata"),
    (("faults",), "onboard.faults"),
)


def build_parser(verb: str | None = None) -> argparse.ArgumentParser:
    """The CLI's parser; with `verb` (one of the known verbs) only that verb's module is loaded."""
    import importlib

    parser = argparse.ArgumentParser(
        prog="onboard",
        description="teletrack on-board processing: telemetry-corrected tracking and segmentation",
    )
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    known = any(verb in names for names, _ in _VERBS)
    for names, module in _VERBS:
        if known and verb not in names:
            continue
        if module == "onboard.cli":  # replay's parser is this module's own
            _replay_parser(sub)
        else:
            importlib.import_module(module).add_parser(sub)
    parser.verb_parsers = sub.choices  # type: ignore[attr-defined]  # for main's unknown flags
    return parser


def _glue_negative_values(argv: list[str]) -> list[str]:
    """`--roi -50,-50,10,10` as `--roi=-50,-50,10,10`: argparse takes a value that starts with
    '-' (and is no plain number) for an option, and answered "expected one argument" rather
    than what is wrong with the box."""
    out: list[str] = []
    for arg in argv:
        if out and out[-1] == "--roi" and re.fullmatch(r"-\d[\d.,\s-]*", arg):
            out[-1] = f"--roi={arg}"
        else:
            out.append(arg)
    return out


#: what a shell reports for a program that SIGPIPE ended (128 + 13), as `yes | head -1` does
EXIT_SIGPIPE = 141


def main(argv: list[str] | None = None) -> int:
    """Run one verb; its status (0, 1 where the verb says what failed, 2 bad input, 75 a refusal
    that may clear by itself, 130 interrupted, 141 a reader of stdout that went away)."""
    try:
        try:
            status = _main(argv)
        except SystemExit:  # argparse's --help or usage line, printed
            sys.stdout.flush()
            raise
        sys.stdout.flush()  # a reader that went away shows here, not as Python exits
        return status
    except BrokenPipeError:
        # `onboard eval … | head -1`: the reader took what it wanted and closed the pipe.
        # Python's recipe (library/signal.html, "Note on SIGPIPE"): point stdout at devnull, so
        # that the flush as Python exits does not fail again, and end quietly; the status is
        # the shell's for a program SIGPIPE ended, as a C tool's would be.  A broken pipe that
        # is not stdout (a socket, a child's stdin) is a fault to see, not a reader done.
        if not _stdout_is_gone():
            raise
        _stdout_to_devnull()
        return EXIT_SIGPIPE


def _stdout_to_devnull() -> None:
    """Point stdout's file descriptor at devnull: what could not be written is dropped, and the
    flush as Python exits does not fail again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)


def _stdout_is_gone() -> bool:
    """True when stdout is a pipe (or socket) whose reader has closed it."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):  # replaced by a test's capture, or closed
        return False
    if not hasattr(select, "poll"):  # no poll (Windows): the recipe's plain answer
        return True
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    return any(events & (select.POLLERR | select.POLLHUP) for _, events in poller.poll(0))


class _WatchedStdout:
    """sys.stdout while a verb runs, noting the write that failed: the verbs' prints name no file,
    so a full disk or an I/O error under stdout was an OSError like any other.  A reader gone
    (BrokenPipeError) is `main`'s to handle."""

    def __init__(self, real) -> None:
        self.real = real
        self.failed: OSError | None = None

    def write(self, text: str) -> int:
        return self._noting(self.real.write, text)

    def flush(self) -> None:
        self._noting(self.real.flush)

    def _noting(self, call, *args):
        try:
            return call(*args)
        except BrokenPipeError:
            raise
        except OSError as exc:
            self.failed = exc
            raise

    def __getattr__(self, name: str):
        return getattr(self.real, name)


def _main(argv: list[str] | None) -> int:
    argv = _glue_negative_values(sys.argv[1:] if argv is None else list(argv))
    parser = build_parser(argv[0] if argv else None)
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # the verb's own usage, not the list of verbs that parse_args would print
        parser.verb_parsers[args.verb].error(f"unrecognized arguments: {' '.join(unknown)}")
    guard = _WatchedStdout(sys.stdout)
    sys.stdout = guard
    try:
        status = _run_verb(args)
        sys.stdout.flush()  # what the verb printed last is still in the buffer
        return status
    except OSError as exc:
        if exc is not guard.failed:
            raise
        # `onboard eval … > /dev/full`: a traceback that named no file.  The verb's own files
        # are written, or named by their own error; what it had to say could not be
        sys.stdout = guard.real
        _stdout_to_devnull()
        print(f"onboard: error: cannot write to standard output: {exc.strerror}", file=sys.stderr)
        return 1
    finally:
        if sys.stdout is guard:
            sys.stdout = guard.real


def _run_verb(args) -> int:
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"onboard: error: {exc}", file=sys.stderr)
        return exc.exit_status
    except OSError as exc:
        if exc.filename is None:
            raise
        # a file the verb was told to read or write: one line that names it, as for a UserError
        print(f"onboard: error: {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("onboard: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
