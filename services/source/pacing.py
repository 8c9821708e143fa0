"""Rate control: original timing, a fixed rate, or as fast as the transport takes it."""

from __future__ import annotations

import dataclasses
import threading
import time

from shared.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Rate:
    """``orig``: the source's own timing (times ``speed``); a number: fixed fps; ``max``: no waiting."""

    mode: str  # "orig", "fixed" or "max"
    fps: float = 0.0
    speed: float = 1.0

    @classmethod
    def parse(cls, text: str, speed: float = 1.0) -> Rate:
        if speed <= 0:
            raise ConfigError(f"--speed {speed}: must be positive")
        if text in ("orig", "max"):
            return cls(text, speed=speed)
        try:
            fps = float(text)
        except ValueError:
            raise ConfigError(f"--rate {text!r}: use orig, max or a frame rate in fps") from None
        if not 0 < fps <= 10_000:
            raise ConfigError(f"--rate {text}: fps must be in (0, 10000]")
        return cls("fixed", fps=fps, speed=speed)


class Pacer:
    """Sleeps until each item's due time; an interrupted wait returns False."""

    def __init__(self, rate: Rate, stop: threading.Event, clock=time.monotonic) -> None:
        self.rate = rate
        self.stop = stop
        self.clock = clock
        self._start_wall: float | None = None
        self._start_media: float | None = None
        self._count = 0

    def due(self, media_time_s: float) -> float | None:
        """Wall-clock due time of the next item, or None for no wait."""
        if self.rate.mode == "max":
            return None
        if self._start_wall is None or self._start_media is None:  # the two are set together
            self._start_wall, self._start_media = self.clock(), media_time_s
        if self.rate.mode == "fixed":
            return self._start_wall + self._count / self.rate.fps
        return self._start_wall + (media_time_s - self._start_media) / self.rate.speed

    def wait(self, media_time_s: float) -> bool:
        due = self.due(media_time_s)
        self._count += 1
        if due is None:
            return not self.stop.is_set()
        return not self.stop.wait(max(0.0, due - self.clock()))
