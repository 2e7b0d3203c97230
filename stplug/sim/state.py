"""Named state of the world: the ego's and the other agents' states over frames (the only module that
knows their columns).

Logs, observations and rollouts hold these records, as Waymax's datatypes do:
a frozen record over one float array whose last axis is the fields below, with
any leading axes (frames, agents). Indexing a record indexes its leading axes
and gives a record again; the fields read as named views.

    EgoStates    (..., 6)  x, y (m, rear axle, world frame), heading (rad), v (m/s),
                           acc (m/s^2, longitudinal, after the actuator lag), steer (rad)
    AgentStates  (..., 5)  x, y (m, box centre, world frame), heading (rad), v (m/s),
                           valid (whether the agent exists at that frame)

The ego's box centre lies REAR_AXLE_TO_CENTER ahead of its rear axle along its
heading (``rear_axle_to_centre`` / ``centre_to_rear_axle``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np

from ..conventions import REAR_AXLE_TO_CENTER
from .geometry import Array

EGO_FIELDS = ("x", "y", "heading", "v", "acc", "steer")
AGENT_FIELDS = ("x", "y", "heading", "v", "valid")
_X, _Y, _HEADING, _V, _ACC, _STEER = range(len(EGO_FIELDS))
_VALID = AGENT_FIELDS.index("valid")
_VALID_THRESHOLD = 0.5  # the valid field is stored as 0.0 / 1.0

S = TypeVar("S", bound="_States")


def _direction(heading: Array) -> Array:
    return np.stack([np.cos(heading), np.sin(heading)], -1)


def rear_axle_to_centre(xy: Array, heading: Array) -> Array:
    """Box centres (..., 2) of rear-axle positions (..., 2) with headings (...)."""
    return xy + REAR_AXLE_TO_CENTER * _direction(heading)


def centre_to_rear_axle(xy: Array, heading: Array) -> Array:
    """Rear-axle positions (..., 2) of box centres (..., 2) with headings (...)."""
    return xy - REAR_AXLE_TO_CENTER * _direction(heading)


@dataclass(frozen=True)
class _States:
    """A float array (..., F) of F named fields; subclasses name them."""

    array: Array
    FIELDS: ClassVar[tuple[str, ...]] = ()  # the field names, set by each subclass

    def __post_init__(self) -> None:
        array = np.asarray(self.array, dtype=np.float64)
        if array.ndim == 0 or array.shape[-1] != len(self.FIELDS):
            raise ValueError(
                f"{type(self).__name__} needs an array (..., {len(self.FIELDS)}) "
                f"[{', '.join(self.FIELDS)}], got shape {array.shape}"
            )
        object.__setattr__(self, "array", array)

    # -------------------------------------------------------------- containers
    def __getitem__(self: S, index: Any) -> S:
        index = index if isinstance(index, tuple) else (index,)
        if any(i is Ellipsis for i in index):
            raise IndexError(f"{type(self).__name__} indexes its leading axes only; no '...'")
        return type(self)(self.array[(*index, slice(None))])

    def __len__(self) -> int:
        return len(self.array)

    def __array__(self, dtype: Any = None, copy: Any = None) -> Array:
        return self.array if dtype is None else self.array.astype(dtype)

    @property
    def shape(self) -> tuple[int, ...]:
        """The leading axes (without the field axis)."""
        return self.array.shape[:-1]

    def copy(self: S) -> S:
        return type(self)(self.array.copy())

    @classmethod
    def stack(cls: type[S], states: Sequence[S], axis: int = 0) -> S:
        return cls(np.stack([s.array for s in states], axis=axis))

    @classmethod
    def concatenate(cls: type[S], states: Sequence[S], axis: int = 0) -> S:
        return cls(np.concatenate([s.array for s in states], axis=axis))

    @classmethod
    def zeros(cls: type[S], *shape: int) -> S:
        return cls(np.zeros((*shape, len(cls.FIELDS))))

    @classmethod
    def from_fields(cls: type[S], **fields: Any) -> S:
        """From every field by name (arrays of one shape, or scalars broadcast to it)."""
        if set(fields) != set(cls.FIELDS):
            raise ValueError(f"{cls.__name__} needs the fields {cls.FIELDS}, got {tuple(fields)}")
        parts = np.broadcast_arrays(*(np.asarray(fields[name], dtype=np.float64) for name in cls.FIELDS))
        return cls(np.stack(parts, axis=-1))

    def replace(self: S, **fields: Any) -> S:
        """A copy with some fields set (values broadcast to the leading axes)."""
        out = self.array.copy()
        for name, value in fields.items():
            out[..., self.FIELDS.index(name)] = value
        return type(self)(out)

    # ------------------------------------------------------------------ fields
    x = property(lambda self: self.array[..., _X], doc="(...) m")
    y = property(lambda self: self.array[..., _Y], doc="(...) m")
    xy = property(lambda self: self.array[..., _X : _Y + 1], doc="(..., 2) m")
    heading = property(lambda self: self.array[..., _HEADING], doc="(...) rad")
    pose = property(lambda self: self.array[..., _X : _HEADING + 1], doc="(..., 3) x, y, heading")
    v = property(lambda self: self.array[..., _V], doc="(...) m/s")

    @property
    def direction(self) -> Array:
        """(..., 2) unit vectors along the heading"""
        return _direction(self.heading)

    @property
    def velocity(self) -> Array:
        """(..., 2) world velocity vectors (m/s) along the heading"""
        return self.v[..., None] * self.direction


@dataclass(frozen=True)
class EgoStates(_States):
    """Ego states (..., 6): see the module docstring."""

    FIELDS = EGO_FIELDS

    acc = property(lambda self: self.array[..., _ACC], doc="(...) m/s^2")
    steer = property(lambda self: self.array[..., _STEER], doc="(...) rad")

    @property
    def centre(self) -> Array:
        """(..., 2) box centres"""
        return rear_axle_to_centre(self.xy, self.heading)


@dataclass(frozen=True)
class AgentStates(_States):
    """Other agents' states (..., 5): see the module docstring."""

    FIELDS = AGENT_FIELDS

    valid = property(lambda self: self.array[..., _VALID] > _VALID_THRESHOLD, doc="(...) bool")


def as_ego_states(states: EgoStates | Array) -> EgoStates:
    """``states`` as an EgoStates record (an array (..., 6) in its layout is wrapped)."""
    return states if isinstance(states, EgoStates) else EgoStates(states)


def as_agent_states(states: AgentStates | Array) -> AgentStates:
    """``states`` as an AgentStates record (an array (..., 5) in its layout is wrapped)."""
    return states if isinstance(states, AgentStates) else AgentStates(states)
