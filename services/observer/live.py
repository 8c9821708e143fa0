"""What the live page shows, kept by the observer: the newest frame as JPEG, with the lumens and the
vanishing point of the same frame and the newest fused state, for any number of web clients.

:class:`LiveFeed` keeps it; how a client is fed, and what each message holds, is on the class.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import json
import struct
import threading

import cv2
import numpy as np

from services.observer.pose_json import pose_of
from shared.messages import (
    Frame,
    FrameEncoding,
    FusedState,
    Heading,
    LumenTracks,
    Message,
    Stream,
    TruthPose,
    VoPose,
)

JPEG_QUALITY = 80  # for BGR8 frames only; JPEG frames are sent as the source encoded them
OVERLAY_MEMORY = 32  # lumens and headings kept by seq, waiting for their frame (or it for them)
FRAME_MEMORY = 8  # recent frames, the newest of which with its lumens is the one sent


@dataclasses.dataclass
class LiveCounters:
    frames: int = 0  # frames the feed was given
    sent: int = 0  # frames sent, over all clients
    skipped: int = 0  # frames a client never got because it was still busy with an earlier one
    clients: int = 0  # clients connected now
    encoded: int = 0  # BGR8 frames JPEG-encoded for the page (only those sent)


@dataclasses.dataclass(eq=False)
class LiveFrame:
    version: int  # increases by one with every frame the feed is given
    frame: Frame
    jpeg: bytes | None = None  # a JPEG frame's own bytes; a BGR8 one's once it is first sent

    @property
    def seq(self) -> int:
        return self.frame.seq

    @property
    def stamp_ns(self) -> int:
        return self.frame.stamp_ns

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the camera matrix's usual name
        return self.frame.K

    @property
    def key(self) -> tuple[int, int]:
        return self.seq, self.stamp_ns


def vanishing_point_px(heading: Heading, K: np.ndarray) -> list[float] | None:
    """Where the heading's direction meets the image, px; None when it is invalid or not ahead."""
    d = np.asarray(heading.d_cam, dtype=np.float64)
    if not heading.valid or d[2] <= 1e-6:
        return None
    uvw = K @ d
    return [float(uvw[0] / uvw[2]), float(uvw[1] / uvw[2])]


def _json_scalar(value):
    """numpy's scalars, which a state built in this process may hold, as JSON numbers."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


class LiveFeed:
    """``update(message)`` from the bus thread; ``packet()`` and ``wait_newer()`` from the web
    server's event loop.

    The feed is latest-only. A client is sent the newest frame whenever it is ready for one, so a slow
    client sees fewer frames rather than older ones, and it never holds up the observer: the bus thread
    only replaces a reference and wakes the waiting clients (``LiveCounters.skipped`` counts the frames
    a client never got, and ``/health`` shows it). JPEG frames are passed on as they arrived, so the
    observer decodes no image; a BGR8 frame is encoded when it is first sent, once for every client, so
    frames nobody is sent (no page open, or a slow one) cost no encoding.
    """

    NAME = "live"
    # The VO's pose and the truth (a simulator's) are drawn beside the fused one; nothing else.
    STREAMS = (Stream.FRAME, Stream.LUMENS, Stream.HEADING, Stream.STATE, Stream.VO, Stream.TRUTH)

    def __init__(self, airway=None) -> None:
        self.airway = airway  # an AirwayMap: the page draws it, and the tip in its frame
        self.counters = LiveCounters()
        self._positions: dict[str, list[float]] = {}  # the newest VO and true positions, world mm
        self._lock = threading.Lock()
        self._encode_lock = threading.Lock()
        self._frames: collections.deque[LiveFrame] = collections.deque(maxlen=FRAME_MEMORY)
        # By (seq, stamp_ns): a restarted source numbers its frames from 0 again.
        self._lumens: dict[tuple[int, int], list[list[float]]] = {}
        self._vp: dict[tuple[int, int], list[float] | None] = {}
        self._state: FusedState | None = None
        self._waiters: set[tuple[asyncio.AbstractEventLoop, asyncio.Event]] = set()
        self.closed = False  # the observer is stopping: clients are let go

    # --- the bus side ---------------------------------------------------------------------------

    def update(self, message: Message) -> None:
        if isinstance(message, Frame):
            self.update_frame(message)
        elif isinstance(message, LumenTracks):
            self.update_lumens(message)
        elif isinstance(message, Heading):
            self.update_heading(message)
        elif isinstance(message, FusedState):
            self.update_state(message)
        elif isinstance(message, (VoPose, TruthPose)):
            with self._lock:
                key = "vo" if isinstance(message, VoPose) else "truth"
                self._positions[key] = [float(x) for x in message.T_world_cam[:3, 3]]

    def update_frame(self, frame: Frame) -> None:
        jpeg = bytes(frame.data) if frame.encoding is FrameEncoding.JPEG else None
        with self._lock:
            version = self._frames[-1].version + 1 if self._frames else 1
            self._frames.append(LiveFrame(version, frame, jpeg))
            self.counters.frames += 1
        self._wake()

    def _jpeg(self, live_frame: LiveFrame) -> bytes | None:
        """The frame's JPEG, encoded on its first send (one client encodes it, the others wait)."""
        with self._encode_lock:
            if live_frame.jpeg is None:
                image = live_frame.frame.image()
                ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                if ok:
                    live_frame.jpeg = buf.tobytes()
                    with self._lock:
                        self.counters.encoded += 1
            return live_frame.jpeg

    def update_lumens(self, tracks: LumenTracks) -> None:
        boxes = [[*map(float, t.box_xyxy), float(t.track_id)] for t in tracks.tracks]
        with self._lock:
            _remember(self._lumens, (tracks.seq, tracks.stamp_ns), boxes)
        self._wake()

    def close(self) -> None:
        """Let every waiting client go (its wait returns None), so that the server can stop."""
        self.closed = True
        self._wake()

    def _wake(self) -> None:
        with self._lock:
            waiters = list(self._waiters)
        for loop, event in waiters:
            loop.call_soon_threadsafe(event.set)

    def update_heading(self, heading: Heading) -> None:
        with self._lock:
            if self._frames:  # the newest frame's camera matrix projects it
                K = self._frames[-1].K
                _remember(self._vp, (heading.seq, heading.stamp_ns), vanishing_point_px(heading, K))
        self._wake()

    def update_state(self, state: FusedState) -> None:
        with self._lock:
            self._state = state

    # --- the web side ---------------------------------------------------------------------------

    def newest(self) -> LiveFrame | None:
        """The newest recent frame with its lumens and heading, else with its lumens, else any.

        "Newest" is the newest frame whose lumens and heading have come: the detector and the depth
        service are a few tens of ms behind the frame, and boxes drawn on a frame they are not of would
        mislead. A frame waits for them only while it is among the last ``FRAME_MEMORY``; with no detector
        or depth service running, frames go out with what there is.
        """
        with self._lock:
            for ready in (
                lambda f: f.key in self._lumens and f.key in self._vp,
                lambda f: f.key in self._lumens,
                lambda f: True,
            ):
                frames = [f for f in self._frames if ready(f)]
                if frames:
                    return frames[-1]
            return None

    def packet(self, frame: LiveFrame) -> bytes:
        """The frame as one WebSocket message: length, JSON header, JPEG (empty if it would not encode).

        Each message to a client is one binary WebSocket message: a 4-byte big-endian length, a JSON header
        of that length (seq, stamp_ns, size, lumen boxes with their SORT ids, the vanishing point in px, the
        newest fused state as ``GET /pose`` gives it), then the JPEG bytes.
        """
        jpeg = self._jpeg(frame) or b""
        with self._lock:
            header = {
                "seq": frame.seq,
                "stamp_ns": frame.stamp_ns,
                "width": frame.frame.width,
                "height": frame.frame.height,
                "lumens": self._lumens.get(frame.key),  # [x1, y1, x2, y2, track id] each; None: not yet
                "vanishing_point_px": self._vp.get(frame.key),
                "state": None if self._state is None else pose_of(self._state),  # as GET /pose has it
                "vo_position_mm": self._positions.get("vo"),
                "truth_position_mm": self._positions.get("truth"),
                "counters": dataclasses.asdict(self.counters),
            }
        text = json.dumps(header, default=_json_scalar).encode()
        return struct.pack(">I", len(text)) + text + jpeg

    async def wait_newer(self, version: int, timeout_s: float) -> LiveFrame | None:
        """The newest frame once it is newer than ``version``; None after ``timeout_s`` without one."""
        frame = self.newest()
        if frame is not None and frame.version > version:
            return frame
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        key = (loop, asyncio.Event())
        with self._lock:
            self._waiters.add(key)
        try:
            while not self.closed:
                key[1].clear()
                frame = self.newest()  # one may have come between the first look and the registration
                if frame is not None and frame.version > version:
                    return frame
                left = deadline - loop.time()
                if left <= 0:
                    return None
                await asyncio.wait_for(key[1].wait(), left)
            return None
        except TimeoutError:
            return None
        finally:
            with self._lock:
                self._waiters.discard(key)

    def airway_lines(self) -> dict | None:
        """The map's centrelines for the page's 3D view (map frame, mm); None without a map."""
        if self.airway is None:
            return None
        return {
            "branches": [
                {"label": b.label, "points_mm": np.round(b.points_mm, 2).tolist()} for b in self.airway
            ]
        }

    def sent(self, frame: LiveFrame, last_version: int) -> None:
        """Count a frame sent to a client whose previous one was ``last_version``."""
        with self._lock:
            self.counters.sent += 1
            if last_version:
                self.counters.skipped += max(0, frame.version - last_version - 1)

    def client(self, delta: int) -> None:
        with self._lock:
            self.counters.clients += delta


def _remember(store: dict, key: tuple[int, int], value) -> None:
    store[key] = value
    while len(store) > OVERLAY_MEMORY:  # the oldest arrival goes (a dict keeps insertion order)
        del store[next(iter(store))]


def live_url(http_port: int) -> str:
    """The live page's address, with the API token when the environment names one (a browser cannot
    send it as a header when it opens a page)."""
    from urllib.parse import quote

    from shared.api_token import api_token

    token = api_token()
    return f"http://127.0.0.1:{http_port}/live" + (f"?token={quote(token)}" if token else "")
