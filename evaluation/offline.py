"""The whole pipeline in one process, frame by frame, with the services' own pure cores.

Each core is built by its service's ``build_core`` from that service's
default flags (plus any overrides), so offline runs the same code, with the
same settings, as the live services. :class:`OfflinePipeline` says in which order.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator

from shared.messages import DepthMap, Frame, Heading, LumenTracks, Message

DEPTH_LAG_FRAMES = 1


@dataclasses.dataclass(frozen=True)
class PipelineFlags:
    """Extra flags per service, as a user would pass them to ``python -m services.<name>``."""

    detector: tuple[str, ...] = ()
    depth: tuple[str, ...] = ()
    vo: tuple[str, ...] = ()
    observer: tuple[str, ...] = ()


def _core(service: str, flags: tuple[str, ...], **kwargs):
    import importlib

    main = importlib.import_module(f"services.{service}.__main__")
    return main.build_core(main.build_parser().parse_args(list(flags)), **kwargs)


class Perception:
    """The detector and the depth service on one frame: lumens, depth map and heading."""

    def __init__(self, flags: PipelineFlags = PipelineFlags()) -> None:
        self.detector = _core("detector", flags.detector)
        self.depth = _core("depth", flags.depth)

    def process(self, frame: Frame) -> tuple[LumenTracks, DepthMap, Heading]:
        lumens = self.detector.update(frame)
        depth, heading = self.depth.update_frame(frame)
        heading = self.depth.update_lumens(lumens) or heading
        return lumens, depth, heading


class Branch:
    """One VO service and the observers on top of it, fed as the live pipeline feeds them."""

    def __init__(self, vo_flags: tuple[str, ...] = (), observers: dict[str, tuple[str, ...]] | None = None):
        self.vo = _core("vo", vo_flags)
        # Offline the observers' join timeout never fires: every frame's join completes.
        self.observers = {name: self.make_observer(flags) for name, flags in (observers or {}).items()}
        self._depth_history: list[DepthMap] = []

    @staticmethod
    def make_observer(flags: tuple[str, ...]):
        return _core("observer", flags, clock=lambda: 0.0)

    def process(self, frame: Frame, depth: DepthMap, heading: Heading) -> list[Message]:
        """The VO pose and looming cue of ``frame``, then each observer's states (tagged by name)."""
        return [m for _, m in self.process_tagged(frame, depth, heading)]

    def process_tagged(self, frame: Frame, depth: DepthMap, heading: Heading) -> list[tuple[str, Message]]:
        self._depth_history.append(depth)
        if len(self._depth_history) > DEPTH_LAG_FRAMES:
            self.vo.update_depth(self._depth_history.pop(0))
        pose, looming = self.vo.update_frame(frame)
        out: list[tuple[str, Message]] = [("vo", pose)] + ([("vo", looming)] if looming is not None else [])
        for name, observer in self.observers.items():
            for message in (pose, heading, looming):
                if message is not None:
                    out += [(name, s) for s in observer.update(message)]
        return out

    def finish(self) -> list[tuple[str, Message]]:
        """States still waiting for a join (the last frames): stepped with what they have."""
        return [(name, s) for name, o in self.observers.items() for s in o.poll(float("inf"))]


class OfflinePipeline:
    """``process(frame) -> [messages]`` in publication order: lumens, depth, heading, vo, looming, state.

    The order of events is the one a live run at a rate the machine keeps up with produces: the
    detector and the depth service see frame i, the VO sees frame i with the depth map of frame
    i - 1 (depth arrives about a frame late), and the observer steps on the complete join of frame
    i. No wall clock is read, so the same frames always give the same messages (``bronchovo replay``
    relies on it).
    """

    def __init__(self, flags: PipelineFlags = PipelineFlags()) -> None:
        self.perception = Perception(flags)
        self.branch = Branch(flags.vo, {"observer": flags.observer})

    def process(self, frame: Frame) -> list[Message]:
        lumens, depth, heading = self.perception.process(frame)
        return [lumens, depth, heading] + self.branch.process(frame, depth, heading)

    def run(self, frames: Iterable[Frame]) -> Iterator[Message]:
        for frame in frames:
            yield from self.process(frame)
        yield from (m for _, m in self.branch.finish())
