"""The live simulator's camera: frames carry their capture time, however late it hands them over."""

import asyncio

from onboard.adapters.camera import NewestFrameSlot
from onboard.adapters.mavlink import companion_now_us
from onboard.adapters.recording import load_recording
from onboard.sim import SimConfig, generate
from onboard.sim.live import LiveClock, SimCamera


def test_a_frame_handed_over_late_is_stamped_with_its_capture_time(tmp_path):
    # the flight's frames were all due a second or more ago: the camera hands them over at once,
    # late, as when its decoder cannot keep up; a camera exposes a frame at its time, so the stamp
    # is that time (stamping the hand-over put the decoder's lateness into the attitude lookup)
    generate(tmp_path / "f", SimConfig(scenario="hover", rig="320x256", seconds=1.0, seed=1))
    recorded = load_recording(tmp_path / "f").frame_times_us
    clock = LiveClock(companion_now_us() - 2_000_000 - recorded[0], recorded[0])
    loop = asyncio.new_event_loop()
    try:
        camera = SimCamera(tmp_path / "f", NewestFrameSlot(loop), clock)
        camera.start()
        camera._thread.join(timeout=30.0)
    finally:
        loop.close()
    assert len(camera.deliveries) == len(recorded)
    assert [d.t_us for d in camera.deliveries] == [clock.frame_us(t) for t in recorded]
    assert min(d.late_ms for d in camera.deliveries) > 900.0
