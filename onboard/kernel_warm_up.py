"""numba's kernels compiled in a short-lived child process, so that the service never holds the
compiler.

numba compiles the kernels on their first call when its on-disk cache (``cache=True``;
``NUMBA_CACHE_DIR`` under the systemd unit) has none for this build, as on the first start after
an install or an upgrade.  A service that compiled them itself kept about 145 MB more resident
for the rest of its run: LLVM's and numba's compiler state (752×480 on one core, 2026-12-25:
VmRSS 498–500 MB after a compiling start against 350–355 MB with the compile in the child).
The cache is shared between processes, so a child that compiles and exits leaves the service
only the cached machine code to load.  With a warm cache the child costs about 1 s of start-up
(its imports and the loads), once per process; when it fails, the service compiles in its own
process as before and says so.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import threading
from typing import Any


class WarmUpStopped(Exception):
    """The service stopped while its child was warming up (`WarmUpChild.stop`, or the stop's
    SIGTERM/SIGINT reaching the child too: systemd signals the whole unit)."""


class WarmUpChild:
    """The child process of one service's warm-up: `run` starts it and waits, `stop` (from the
    service's stop, any thread) kills it, or keeps it from starting."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._proc: subprocess.Popen[str] | None = None
        self._stopped = False

    def run(self, camera: Any, engine_config: Any, *, timeout_s: float = 1800.0) -> str | None:
        """Run `compile_kernels(camera, engine_config)` in a child Python and wait for it.

        Returns None when it ran to the end, else why it did not (the caller's in-process
        warm-up then compiles what the child did not: a child that crashed, one killed by the
        kernel's OOM killer); raises WarmUpStopped when the service is stopping."""
        from onboard.config import engine_sections

        payload = json.dumps({"camera": dataclasses.asdict(camera), "engine": engine_sections(engine_config)})
        try:
            with self._lock:
                if self._stopped:
                    raise WarmUpStopped()
                self._proc = proc = subprocess.Popen(
                    [sys.executable, "-m", "onboard.kernel_warm_up"], stdin=subprocess.PIPE,
                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            try:
                _, err = proc.communicate(payload, timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
                return f"it took over {timeout_s:.0f} s"
        except OSError as exc:
            return f"{type(exc).__name__}: {exc}"
        finally:
            with self._lock:
                self._proc = None
        if self._stopped or proc.returncode in (-signal.SIGTERM, -signal.SIGINT):
            raise WarmUpStopped()
        if proc.returncode != 0:
            lines = [line for line in err.strip().splitlines() if line.strip()]
            return f"exit status {proc.returncode}: {lines[-1] if lines else 'no output'}"
        return None

    def stop(self) -> None:
        """Kill the child if it runs, and start none from now on (numba writes its cache files
        whole, so the next start compiles again)."""
        with self._lock:
            self._stopped = True
            if self._proc is not None and self._proc.poll() is None:
                self._proc.kill()


def warm_up_frames(camera: Any) -> tuple[Any, Any]:
    """Two textured uint8 colour frames of the camera's size, the second the first moved by
    (3, 2) px: what the warm-ups feed the per-frame work (`compile_kernels`,
    `service.warm_up_compute`)."""
    import cv2
    import numpy as np

    h, w = camera.height_px, camera.width_px
    small = np.random.default_rng(0).integers(0, 255, (max(h // 8, 2), max(w // 8, 2), 3), dtype=np.uint8)
    a = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    return a, np.roll(a, (2, 3), axis=(0, 1))


def compile_kernels(camera: Any, engine_config: Any) -> None:
    """Call every numba kernel a flight can call once, so that each is compiled or loaded from
    the cache: the background model's, every path (`background.warm_up`), and the one-pass
    gradient of the registration's tiles (`refine_translation` on two frames of the camera's
    size).  The rest of `service.warm_up_compute` (FFT plans, OpenCV, the tracker) compiles
    nothing, so the child leaves it to the service."""
    import numpy as np

    from onboard.core.background import BackgroundConfig
    from onboard.core.background import warm_up as warm_up_background
    from onboard.core.registration import refine_translation

    warm_up_background(engine_config.background or BackgroundConfig())
    a, b = warm_up_frames(camera)
    refine_translation(a, b, np.eye(3), bound_px=20.0)


def main() -> None:
    """The child: the camera and the engine's sections as JSON on stdin (`WarmUpChild.run`)."""
    doc = json.loads(sys.stdin.read())
    from onboard.config import config_from_dict
    from onboard.core.types import CameraModel

    compile_kernels(CameraModel(**doc["camera"]),
                    config_from_dict(doc["engine"], name="warm-up").engine_config())


if __name__ == "__main__":
    main()
