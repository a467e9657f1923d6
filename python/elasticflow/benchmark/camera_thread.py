"""A simulated camera slower than the control loop, in its own thread (docs/vision.md).

The runner's MuJoCo robots (:class:`~elasticflow.benchmark.metaworld.MetaWorldRobot`,
:class:`~elasticflow.benchmark.libero.LiberoRobot`) render a pixel policy's frames here, so a
control tick never waits for a render: the thread copies the simulator's state under the
robot's lock (microseconds; the tick holds the same lock while it steps the physics), then
rebuilds the kinematics on its own ``MjData`` and renders every view without the lock. A suite
says how through a :class:`CameraScene`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from elasticflow.deploy.run_log import Histogram

__all__ = ["CameraScene", "CameraThread", "Frames", "prepare_gl"]

#: The frames of one render: ``{image key: uint8 [H, W, 3]}``, upright, as the policy was
#: trained on them.
Frames = Mapping[str, npt.NDArray[np.uint8]]


def prepare_gl() -> None:
    """Call before the process's first off-screen GL context (every renderer of the suites
    does). Triton, which ``torch.compile`` and the optimisers' dynamo guards import on first
    use, brings its own LLVM; imported after Mesa's software EGL has loaded its LLVM, it
    crashes the process (SIGSEGV: a render, then ``torch.optim.AdamW``). Imported first, both
    live side by side."""
    import importlib.util
    import sys

    if "triton" not in sys.modules and importlib.util.find_spec("triton") is not None:
        import triton  # type: ignore[import-untyped]  # noqa: F401


class CameraScene(Protocol):
    """What a :class:`CameraThread` needs from a simulator."""

    def snapshot(self) -> tuple[Any, int]:
        """The live simulator state to render (copies, taken under the robot's lock) and the
        control step it belongs to."""
        ...

    def open(self) -> Any:
        """Makes the renderer(s) in the calling thread (a GL context is its thread's)."""
        ...

    def render(self, renderer: Any, snapshot: Any) -> Frames:
        """Every view of ``snapshot``, without the lock (on the thread's own ``MjData``)."""
        ...

    def close_renderer(self, renderer: Any) -> None: ...


class CameraThread:
    """Renders the newest simulator state at ``hz`` in its own thread.

    :attr:`latest` is the newest frames and the control step they show; a render that takes
    longer than the period delays the next one (frames are dropped, never queued).
    :attr:`render_s` holds the seconds per render (copy, kinematics, every view) after the
    first, which also makes the GL context.
    """

    def __init__(self, scene: CameraScene, hz: float, lock: threading.Lock) -> None:
        if not 0.0 < hz <= 1000.0:
            raise ValueError(f"camera_hz: must be in (0, 1000] Hz, got {hz}")
        self.scene, self.hz, self.lock = scene, float(hz), lock
        self.latest: tuple[Frames, int] | None = None
        self.frames = 0
        self.render_s = Histogram()
        self.error: str | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        # renders asked for (refresh) and the request the newest frames' state was copied at
        self._wanted = 0
        self._rendered = 0

    def start(self, timeout_s: float = 60.0) -> None:
        """Starts the thread and waits for its first frames (the GL context is made then)."""
        self._thread = threading.Thread(target=self._run, name="elasticflow-camera", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s) or self.latest is None:
            self.stop()
            raise RuntimeError(f"camera: no first frame in {timeout_s:g} s ({self.error})")

    def refresh(self, timeout_s: float = 60.0) -> None:
        """Renders the current state now (after a reset, before the clock starts) and waits
        for it: frames whose state was copied after this call, never ones the thread was
        rendering from the state before."""
        self._wanted += 1
        want = self._wanted
        end = time.perf_counter() + timeout_s
        while self._rendered < want:
            if self.error is not None or time.perf_counter() > end:
                raise RuntimeError(f"camera: no frame after the reset in {timeout_s:g} s "
                                   f"({self.error})")  # fmt: skip
            self._ready.wait(0.01)
            self._ready.clear()

    def _run(self) -> None:
        try:
            renderer = self.scene.open()
        except Exception as e:  # no GL: start() reports it
            self.error = f"{type(e).__name__}: {e}"
            self._ready.set()
            return
        period = 1.0 / self.hz
        due = time.perf_counter()
        try:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                with self.lock:
                    snap, step = self.scene.snapshot()
                    request = self._wanted
                frames = self.scene.render(renderer, snap)
                self.latest = (frames, step)
                if self.frames:
                    self.render_s.add(time.perf_counter() - t0)
                self.frames += 1
                self._rendered = request
                self._ready.set()
                due = max(due + period, time.perf_counter())
                while not self._stop.is_set() and self._wanted == request:
                    left = due - time.perf_counter()
                    if left <= 0:
                        break
                    self._stop.wait(min(left, 0.002))
        except Exception as e:  # reported by observe() as a robot error
            self.error = f"{type(e).__name__}: {e}"
        finally:
            self.scene.close_renderer(renderer)

    def newest(self) -> tuple[Frames, int]:
        """The newest frames and the control step they show, for an observation (the thread
        was started before any): RuntimeError with the thread's error if it failed."""
        if self.error is not None:
            raise RuntimeError(f"camera: {self.error}")
        latest = self.latest
        assert latest is not None  # started before any observation
        return latest

    def stats(self) -> dict[str, Any]:
        """``camera_hz``, ``frames`` rendered, ``render_ms`` p50 / p99."""
        ms = self.render_s
        return {
            "camera_hz": self.hz,
            "frames": self.frames,
            "render_ms_p50": ms.percentile(50) * 1e3,
            "render_ms_p99": ms.percentile(99) * 1e3,
        }

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
