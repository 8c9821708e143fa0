"""The observer's REST API: the live fused pose, the trajectory so far, and the pipeline's health.

The app is :func:`create_app`.
"""

from __future__ import annotations

import collections
import hmac
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

from fastapi import Depends, FastAPI, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from services.observer.pose_json import pose_of
from shared.messages import FusedState, ObserverStatus

if TYPE_CHECKING:  # the page's feed is built by the service, not here
    from services.observer.live import LiveFeed

NO_STATE = "no fused state yet: the observer has not received a frame's measurements"
UNAUTHORIZED = "missing or wrong bearer token"
NO_MAP = "no airway map: the observer runs without --airway"
INT64_MAX = 2**63 - 1  # stamps are int64 nanoseconds
STATIC = Path(__file__).resolve().parent / "static"  # the live page and its vendored three.js


def live_status(status: ObserverStatus, seconds_since_update: float | None, stale_s: float, lost_s: float):
    """The stepped status, downgraded when the observer has stopped stepping for a while (wall time).

    The stepped status judges the inputs the observer got; this judges the ones it stopped getting.
    """
    quiet = seconds_since_update or 0.0
    if quiet > lost_s:
        return ObserverStatus.LOST
    if quiet > stale_s and status is ObserverStatus.OK:
        return ObserverStatus.DEGRADED
    return status


class TrajectoryLog:
    """The fused states so far (bounded), written by the service loop, read by the REST threads."""

    def __init__(self, maxlen: int = 200_000, clock=time.monotonic) -> None:
        self._states: collections.deque[FusedState] = collections.deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self._clock = clock
        self._appended_s: float | None = None

    def append(self, state: FusedState) -> None:
        with self._lock:
            self._states.append(state)
            self._appended_s = self._clock()

    def seconds_since_update(self) -> float | None:
        """Wall time since the observer last stepped; None before the first step."""
        with self._lock:
            return None if self._appended_s is None else self._clock() - self._appended_s

    def latest(self) -> FusedState | None:
        with self._lock:
            return self._states[-1] if self._states else None

    def since(self, stamp_ns: int, limit: int) -> list[FusedState]:
        with self._lock:
            snapshot = list(self._states)
        return [s for s in snapshot if s.stamp_ns > stamp_ns][:limit]

    def __len__(self) -> int:
        with self._lock:
            return len(self._states)


WAIT_FRAME_S = 1.0  # a live client waiting this long for a frame waits again (and notices a close)
# Module level, so the dependency's (postponed) annotation below can name it.
BEARER = HTTPBearer(auto_error=False, description="the observer's API token (--http-token-file)")


class MapView(BaseModel):
    """The tip in the airway map (with --airway): what a clinician asks, "which airway am I in"."""

    position_mm: list[float] = Field(description="tip position, mm, map frame (the airway map's coordinates)")
    orientation_quat_xyzw: list[float] = Field(description="camera-to-map rotation")
    branch_id: int = Field(description="the map branch holding most of the probability")
    label: str = Field(
        description="its anatomical label: trachea, RMB, LMB, BI, a lobar bronchus or a path code"
    )
    lobe: str = Field(description="trachea, RMB, LMB, BI or the lobe (RUL, RML, RLL, LUL, LLL)")
    generation: int = Field(description="branch generation, the trachea 0")
    distance_along_branch_mm: float = Field(description="from the branch's start, mm")
    confidence: float = Field(description="probability of branch_id, 0 to 1")
    runner_up: dict | None = Field(
        description="the next most probable branch while it holds mass: {branch_id, label, confidence}"
    )
    status: str = Field(description="ok, ambiguous (say the runner-up too) or lost (relocalising)")
    target_distance_mm: float | None = Field(description="along the airway to --target, mm")
    target_path: list[int] = Field(description="branch ids from here to the target's branch")


class Pose(BaseModel):
    seq: int = Field(description="seq of the newest frame that contributed")
    stamp_ns: int = Field(description="capture stamp of that frame, ns since the epoch")
    status: str = Field(description="initializing, ok, degraded or lost")
    position_mm: list[float] = Field(description="tip position, mm, world frame (x forward at the entry)")
    direction: list[float] = Field(description="unit forward axis d_hat, world frame")
    phi: float = Field(description="twist angle of d_hat, rad")
    theta: float = Field(description="bend angle of d_hat, rad")
    orientation_quat_xyzw: list[float] = Field(
        description="camera-to-world rotation: the VO's (its last one while the VO is lost)"
    )
    speed_mm_s: float = Field(description="insertion speed v_hat, mm/s")
    kappa: float = Field(description="scale of the looming cue, v_tilde = kappa v")
    map: MapView | None = Field(None, description="the tip in the airway map; null without --airway")


class LivePose(Pose):
    age_ms: float = Field(description="now minus stamp_ns: how old the frame behind this pose is")
    since_update_ms: float = Field(
        description="wall time since the observer last stepped; when its inputs stop altogether, "
        "status turns degraded after stale_after_s and lost after lost_after_s of this"
    )


class Trajectory(BaseModel):
    poses: list[Pose]
    next_since: int = Field(description="pass as ?since= to get only what came after this answer")
    total: int = Field(description="fused states kept in memory")


class Health(BaseModel):
    observer: dict = Field(description="this process's own counters and join statistics")
    services: dict = Field(description="each service of the scope: alive (liveliness) and its counters")


def _bearer(credentials: HTTPAuthorizationCredentials | None) -> str | None:
    return None if credentials is None else credentials.credentials


def _same_token(given: str | None, expected: str) -> bool:
    # Compared as bytes: compare_digest takes str only when it is ASCII.
    return given is not None and hmac.compare_digest(given.encode(), expected.encode())


def bearer_guard(token: str) -> Callable:
    """A FastAPI dependency that lets a request through only with ``Authorization: Bearer <token>``."""

    def require_token(credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)]) -> None:
        if not _same_token(_bearer(credentials), token):
            raise HTTPException(status_code=401, detail=UNAUTHORIZED, headers={"WWW-Authenticate": "Bearer"})

    return require_token


def create_app(
    trajectory: TrajectoryLog,
    health: Callable[[], dict],
    clock_ns: Callable[[], int] = time.time_ns,
    stale_after_s: float = 0.5,
    lost_after_s: float = 2.0,
    token: str | None = None,
    live: LiveFeed | None = None,
) -> FastAPI:
    """The REST app; with ``token`` set, /pose, /trajectory and /health need it as a bearer token.
    With ``live``, also the live page (``/live``, and ``/`` redirects to it) and its frames.

    It knows nothing of Zenoh: it reads the fused states from a :class:`TrajectoryLog` and the
    pipeline's health from a callable, so tests can serve it from memory and the service from the bus.

    With a ``token``, every data endpoint (/pose, /trajectory, /health) answers 401 unless the
    request carries ``Authorization: Bearer <token>``; the OpenAPI document (/openapi.json) stays
    open and declares the scheme.

    The pose's orientation is the fused state's ``R_world_cam``: the VO's camera orientation while
    it tracks, and its last one while it does not (see ``services/observer/measurements.py``).
    """
    app = FastAPI(
        title="bronchovo observer",
        version="1",
        description="The fused bronchoscope tip pose from the high-gain observer.",
    )
    deps = [Depends(bearer_guard(token))] if token else []
    refused: dict[int | str, dict[str, Any]] = {401: {"description": UNAUTHORIZED}} if token else {}

    @app.get(
        "/pose",
        response_model=LivePose,
        dependencies=deps,
        responses={**refused, 503: {"description": NO_STATE}},
    )
    def get_pose() -> dict:
        """The latest fused state. 503 until the observer has stepped once."""
        state = trajectory.latest()
        if state is None:
            raise HTTPException(status_code=503, detail=NO_STATE)
        quiet_s = trajectory.seconds_since_update() or 0.0
        pose = {
            **pose_of(state),
            "age_ms": (clock_ns() - state.stamp_ns) / 1e6,
            "since_update_ms": quiet_s * 1e3,
        }
        pose["status"] = live_status(state.status, quiet_s, stale_after_s, lost_after_s).value
        return pose

    @app.get("/trajectory", response_model=Trajectory, dependencies=deps, responses=refused)
    def get_trajectory(
        since: int | None = Query(
            None, ge=0, le=INT64_MAX, description="only states with stamp_ns greater than this (int64 ns)"
        ),
        limit: int = Query(10_000, ge=1, le=100_000, description="at most this many states"),
    ) -> dict:
        """The fused trajectory, oldest first."""
        states = trajectory.since(-1 if since is None else since, limit)
        return {
            "poses": [pose_of(s) for s in states],
            "next_since": states[-1].stamp_ns if states else (since or 0),
            "total": len(trajectory),
        }

    @app.get("/health", response_model=Health, dependencies=deps, responses=refused)
    def get_health() -> dict:
        """Liveliness, rates and error counters of every service on the scope."""
        return health()

    if live is not None:
        _add_live_page(app, live, token, deps, refused)
    return app


def _add_live_page(app: FastAPI, live: LiveFeed, token: str | None, deps: list, refused: dict) -> None:
    """``/live``: the page, which a browser opens as ``/live?token=...`` (it cannot send a bearer
    header when it navigates); ``/live/ws``: its frames, the token as the WebSocket's second
    subprotocol after ``bearer`` (nor on a WebSocket) or as ``?token=``; ``/live/assets``: its
    code, which holds no data and needs no token."""

    @app.get("/", include_in_schema=False)
    def root(request: Request) -> RedirectResponse:
        query = request.url.query
        return RedirectResponse("/live" + (f"?{query}" if query else ""))

    @app.get("/live", response_class=FileResponse, responses=refused)
    def live_page(
        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)],
        query_token: str | None = Query(None, alias="token", description="the API token, for a browser"),
    ) -> FileResponse:
        """The operator's live view: video with lumens and heading, trajectory, status, speed."""
        if token and not (_same_token(query_token, token) or _same_token(_bearer(credentials), token)):
            raise HTTPException(status_code=401, detail=UNAUTHORIZED, headers={"WWW-Authenticate": "Bearer"})
        return FileResponse(STATIC / "live.html", media_type="text/html")

    @app.get("/live/airway", dependencies=deps, responses={**refused, 404: {"description": NO_MAP}})
    def live_airway() -> dict:
        """The airway map's centrelines (map frame, mm) that the live page draws."""
        lines = live.airway_lines()
        if lines is None:
            raise HTTPException(status_code=404, detail=NO_MAP)
        return lines

    app.mount("/live/assets", StaticFiles(directory=STATIC), name="live-assets")

    @app.websocket("/live/ws")
    async def live_frames(ws: WebSocket) -> None:
        offered = [p.strip() for p in ws.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
        bearer = offered[:1] == ["bearer"]
        # A token with "/", "+" or "=" (RFC 6750 allows them) is no subprotocol: it comes as ?token=.
        given = offered[1] if bearer and len(offered) > 1 else ws.query_params.get("token")
        if token and not _same_token(given, token):
            await ws.close(code=1008)  # before accepting: the handshake is refused (HTTP 403)
            return
        await ws.accept(subprotocol="bearer" if bearer else None)
        live.client(+1)
        last = 0
        try:
            while not live.closed:
                await ws.receive_text()  # the page asks for one frame at a time: its backpressure
                frame = None
                while frame is None and not live.closed:
                    frame = await live.wait_newer(last, WAIT_FRAME_S)
                if frame is None:
                    break
                await ws.send_bytes(live.packet(frame))
                live.sent(frame, last)
                last = frame.version
            await ws.close(code=1001)  # going away: the observer stops
        except WebSocketDisconnect:
            pass
        finally:
            live.client(-1)
