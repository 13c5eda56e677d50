"""The input seam of the render server: every control device becomes a stream of ControlStates.

The viewer does not care whether the operator drives with a USB steering wheel, a glfw
joystick, the keyboard and mouse or a scripted demo path: each backend is an
:class:`InputSource` whose :meth:`InputSource.poll` returns one normalised
:class:`ControlState` (steering in [-1, 1], pedals in [0, 1], edge-triggered button events
since the previous poll), and :class:`render_server.input.orbit.OrbitController` turns those
into a virtual camera. ``poll`` never blocks for more than about a millisecond, so the render
loop calls it once per frame; :meth:`InputSource.poll_async` is the same for asyncio callers.
Input configs read their ``[input.*]`` tables with ``common.config_table.ConfigTable`` (the
scene loader's reader), so every key is type-checked and unknown keys are rejected by name.
"""

from __future__ import annotations

import abc
import enum
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

# the config-table reader is shared with the scene loader; re-exported for input configs
from common.config_table import ConfigTable as ConfigTable
from common.errors import ConfigError


class Action(enum.Enum):
    """A discrete operator command; sources report it once per press (edge-triggered)."""

    RESET = "reset"
    ELEVATION_UP = "elevation_up"
    ELEVATION_DOWN = "elevation_down"
    TOGGLE_HUD = "toggle_hud"
    SCREENSHOT = "screenshot"

    @classmethod
    def parse(cls, name: str, *, file: str | None = None, key: str | None = None) -> Action:
        try:
            return cls(name)
        except ValueError:
            names = ", ".join(a.value for a in cls)
            raise ConfigError(f"unknown action '{name}' (known: {names})", file=file,
                              key=key) from None


@dataclass(frozen=True)
class ControlState:
    """One poll's worth of normalised controls.

    ``steering``: -1 full left .. +1 full right (self-centring devices rest at 0).
    ``throttle`` / ``brake``: 0 released .. 1 fully pressed (the orbit zooms in / out).
    ``elevation``: -1 .. +1 continuous elevation input (keyboard up/down, a stick axis).
    ``zoom_steps``: mouse-wheel clicks since the last poll, positive = zoom in.
    ``azimuth_delta_deg`` / ``elevation_delta_deg``: direct pose nudges (mouse drag).
    ``events``: actions pressed since the last poll (each press reported once).
    ``timestamp_ns``: time.monotonic_ns() when the state was sampled.
    """

    steering: float = 0.0
    throttle: float = 0.0
    brake: float = 0.0
    elevation: float = 0.0
    zoom_steps: float = 0.0
    azimuth_delta_deg: float = 0.0
    elevation_delta_deg: float = 0.0
    events: frozenset[Action] = field(default_factory=frozenset)
    timestamp_ns: int = 0

    def __post_init__(self) -> None:
        # Clamp once here so every consumer can rely on the documented ranges.
        object.__setattr__(self, "steering", _clamp(self.steering, -1.0, 1.0))
        object.__setattr__(self, "elevation", _clamp(self.elevation, -1.0, 1.0))
        object.__setattr__(self, "throttle", _clamp(self.throttle, 0.0, 1.0))
        object.__setattr__(self, "brake", _clamp(self.brake, 0.0, 1.0))
        if not isinstance(self.events, frozenset):
            object.__setattr__(self, "events", frozenset(self.events))

    def pressed(self, action: Action) -> bool:
        return action in self.events


def _clamp(x: float, lo: float, hi: float) -> float:
    x = float(x)
    if x != x:  # NaN from a broken device must not poison the camera pose
        return 0.0 if lo <= 0.0 <= hi else lo
    return lo if x < lo else hi if x > hi else x


#: the resting state: wheel centred, pedals up, nothing pressed
NEUTRAL = ControlState()


def merge_states(states: Iterable[ControlState]) -> ControlState:
    """Combine several sources (wheel + keyboard): axes add and clamp, pedals take the
    strongest press, events and nudges accumulate."""
    st = list(states)
    if not st:
        return ControlState(timestamp_ns=time.monotonic_ns())
    return ControlState(
        steering=sum(s.steering for s in st),
        throttle=max(s.throttle for s in st),
        brake=max(s.brake for s in st),
        elevation=sum(s.elevation for s in st),
        zoom_steps=sum(s.zoom_steps for s in st),
        azimuth_delta_deg=sum(s.azimuth_delta_deg for s in st),
        elevation_delta_deg=sum(s.elevation_delta_deg for s in st),
        events=frozenset().union(*(s.events for s in st)),
        timestamp_ns=max(s.timestamp_ns for s in st),
    )


def apply_deadzone(x: float, deadzone: float) -> float:
    """Zero inside ``|x| < deadzone`` and rescale the rest so the output still reaches +-1
    (no jump at the deadzone edge)."""
    if deadzone <= 0.0:
        return x
    a = abs(x)
    if a <= deadzone:
        return 0.0
    return (1.0 if x > 0 else -1.0) * min(1.0, (a - deadzone) / (1.0 - deadzone))


class InputSource(abc.ABC):
    """Base of every control backend. ``poll`` is cheap and non-blocking; ``close`` is
    idempotent; a source is a context manager."""

    name: str = "input"

    @abc.abstractmethod
    def poll(self) -> ControlState:
        """The current controls plus the actions pressed since the previous poll."""

    async def poll_async(self) -> ControlState:
        """Asyncio form of :meth:`poll` (poll never blocks, so it runs inline)."""
        return self.poll()

    def close(self) -> None:  # noqa: B027 - sources without resources need nothing
        """Release the device; safe to call more than once."""

    def __enter__(self) -> InputSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class NullInput(InputSource):
    """The headless null object: always neutral, no events."""

    name = "null"

    def poll(self) -> ControlState:
        return ControlState(timestamp_ns=time.monotonic_ns())


class CombinedInput(InputSource):
    """Several sources polled together and merged with :func:`merge_states`."""

    name = "combined"

    def __init__(self, sources: Sequence[InputSource]) -> None:
        self.sources = tuple(sources)

    def poll(self) -> ControlState:
        return merge_states(s.poll() for s in self.sources)

    def close(self) -> None:
        for s in self.sources:
            s.close()
