"""The observer's checkpoint on the cart: its estimate, written atomically a few times a second, so a
restarted observer (kill -9, the launcher or compose brings it back) goes on from where it was instead
of from the VO's position, which with gains that trust the VO little is tens of mm away.

The file's format is on :func:`save`.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from pathlib import Path

import msgpack

log = logging.getLogger(__name__)

SCHEMA = "bronchovo.observer-checkpoint/1"
WRITE_EVERY_S = 0.2  # "a few times a second": at most this much of the estimate is lost to a kill
MAX_AGE_S = 10.0  # older than this, the tip has moved on too far for the estimate to be worth keeping
ENV = "BRONCHOVO_CHECKPOINT"


def default_path(prefix: str, scope: str, listen: list[str] | tuple[str, ...] = ()) -> Path:
    """One file per key space and listening endpoint: two scopes on one cart, or two runs of one scope
    side by side (tests, a second pipeline on other ports), never resume each other's estimate; a
    restarted observer has its predecessor's flags, so it finds the file again."""
    name = "-".join([prefix, scope, *listen])
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
    return Path(tempfile.gettempdir()) / f"bronchovo-observer-{safe}.ckpt"


def save(path: Path, core_snapshot: dict, now_unix_s: float | None = None) -> None:
    """Write the checkpoint at ``path``.

    The file is msgpack: ``{"schema", "saved_unix_s", "core": ObserverCore.snapshot()}``. It is
    written to a temporary name beside it and renamed over it, so a reader never sees half a file,
    however the writer dies.
    """
    record = {
        "schema": SCHEMA,
        "saved_unix_s": time.time() if now_unix_s is None else now_unix_s,
        "core": core_snapshot,
    }
    payload = msgpack.packb(record, use_bin_type=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(payload)
    os.replace(tmp, path)  # atomic on POSIX: the old checkpoint or the new one, never a mix


def load(path: Path, max_age_s: float = MAX_AGE_S, now_unix_s: float | None = None) -> dict | None:
    """The core snapshot of a fresh checkpoint; None (and why, in the log) when there is none to use.

    Whether a checkpoint belongs to the run that resumes is decided by the observer's core on the
    first message it gets (same stamps, seqs that go on); here only its age is judged.
    """
    try:
        record = msgpack.unpackb(path.read_bytes(), raw=False)
    except FileNotFoundError:
        return None
    except (OSError, ValueError, msgpack.UnpackException) as exc:
        log.warning("observer: checkpoint %s unreadable (%s); starting afresh", path, exc)
        return None
    ours = isinstance(record, dict) and record.get("schema") == SCHEMA
    if not ours or not isinstance(record.get("core"), dict):
        log.warning("observer: checkpoint %s is not an observer checkpoint of this version; ignored", path)
        return None
    now = time.time() if now_unix_s is None else now_unix_s
    saved = record.get("saved_unix_s")
    age = now - saved if isinstance(saved, int | float) else float("inf")
    if not 0 <= age <= max_age_s:
        log.info("observer: checkpoint %s is %.1f s old (limit %.0f s); not used", path, age, max_age_s)
        return None
    return record["core"]


class CheckpointWriter:
    """Writes the core's snapshot at most every ``WRITE_EVERY_S``, and only after it has stepped."""

    def __init__(self, path: Path, every_s: float = WRITE_EVERY_S, clock=time.monotonic) -> None:
        self.path = path
        self.every_s = every_s
        self.clock = clock
        self._written_s = -float("inf")
        self._written_seq: int | None = None
        self.errors = 0

    def maybe_write(self, core) -> bool:
        now = self.clock()
        latest = core.latest
        if now - self._written_s < self.every_s or latest is None or latest.seq == self._written_seq:
            return False
        self._written_s = now
        try:
            save(self.path, core.snapshot())
        except OSError as exc:  # a full or read-only disk costs the checkpoint, never the estimate
            self.errors += 1
            if self.errors == 1 or self.errors % 1000 == 0:
                log.warning("observer: cannot write checkpoint %s: %s", self.path, exc)
            return False
        self._written_seq = latest.seq
        return True
