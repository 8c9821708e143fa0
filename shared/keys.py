"""Key expressions: ``<prefix>/<scope>/<stream>``, so two scopes on one network never mix."""

from __future__ import annotations

import dataclasses
import re

from shared.errors import ConfigError
from shared.messages import Stream

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


@dataclasses.dataclass(frozen=True)
class KeySpace:
    """The keys of one scope. ``prefix`` may have several chunks; ``scope`` is one."""

    prefix: str = "bronchovo"
    scope: str = "default"

    def __post_init__(self) -> None:
        chunks = self.prefix.split("/")
        if not all(_CHUNK.match(c) for c in chunks):
            raise ConfigError(f"prefix {self.prefix!r}: use chunks of [A-Za-z0-9_.-] joined by '/'")
        if not _CHUNK.match(self.scope):
            raise ConfigError(f"scope {self.scope!r}: use one chunk of [A-Za-z0-9_.-]")

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.scope}"

    def stream(self, stream: Stream) -> str:
        return f"{self.base}/{stream.value}"

    def alive(self, service: str) -> str:
        return f"{self.base}/alive/{service}"

    def alive_all(self) -> str:
        return f"{self.base}/alive/*"

    def stats(self, service: str) -> str:
        return f"{self.base}/stats/{service}"

    def latest(self, stream: Stream) -> str:
        """Where a queryable answers with the newest message of ``stream`` (the observer's state)."""
        return f"{self.base}/latest/{stream.value}"

    def everything(self) -> str:
        return f"{self.base}/**"

    def stream_of(self, key: str) -> Stream | None:
        """The stream a data key belongs to, or None for a key outside this scope's streams."""
        head, _, last = key.rpartition("/")
        if head != self.base:
            return None
        try:
            return Stream(last)
        except ValueError:
            return None
