"""Frame pacing for the explorer: one thread owns the GL renderer and pushes card images.

ipywidgets has no back-pressure, so frames sent faster than the browser shows them are lost
work and delay the newest one. `FrameLoop` coalesces requests: any number of `request()` calls
between two frames produce one call of `draw()`, at most `fps` times per second. The GL context
is created, used and released on this one thread.
"""

from __future__ import annotations

import threading
import time
from typing import Callable


class FrameLoop:
    """Call `draw()` on a worker thread after `request()`, at most `fps` times a second.

    `draw()` returns True to be called again at the next frame (an animation), False to sleep
    until the next request. `on_error(exception)` receives what `draw()` raises; the loop goes on.
    `cleanup()` runs on the loop's thread when it stops.
    """

    def __init__(self, draw: Callable[[], bool], *, fps: float = 30.0,
                 on_error: Callable[[BaseException], None] | None = None,
                 cleanup: Callable[[], None] | None = None, name: str = "matview-frames"):
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.interval = 1.0 / fps
        self._draw = draw
        self._on_error = on_error
        self._cleanup = cleanup
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.frames = 0
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def request(self) -> None:
        self._wake.set()

    def close(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._wake.set()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _loop(self) -> None:
        next_frame = time.perf_counter()
        animate = False
        try:
            while not self._stop.is_set():
                if not animate:
                    self._wake.wait()
                if self._stop.is_set():
                    break
                delay = next_frame - time.perf_counter()
                if delay > 0:
                    self._stop.wait(delay)
                    if self._stop.is_set():
                        break
                self._wake.clear()
                next_frame = time.perf_counter() + self.interval
                try:
                    animate = bool(self._draw())
                except Exception as error:
                    animate = False
                    if self._on_error is not None:
                        self._on_error(error)
                self.frames += 1
        finally:
            if self._cleanup is not None:
                self._cleanup()
