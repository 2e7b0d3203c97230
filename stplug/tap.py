"""Where a planner's tensors live: sites, layouts and the Tap that names them.

A *site* is a string in a small grammar:

    "decoder"                          the output of module ``decoder``
    "decoder@query" / "decoder@0"      an argument of its call (keyword or position)
    "decoder@enc_data[mask]"           ... followed by accessors into dicts, tuples, lists
    "heads[0][1]"                      accessors into a module's output
    "[trajectory]"                     the planner's own output (module path empty)

A *layout* is an einops-style list of axis names, e.g. ``"b r m d"``. ``b`` is
the batch axis and ``d`` the feature axis; every other axis of the planning
layout is a query axis (reference lines, modes, ...). The Tap pairs each role
(planning, queries, scene, ...) with a (site, layout) and is saved as JSON
with every adapter.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

BATCH_AXIS = "b"
FEATURE_AXIS = "d"
TIME_AXIS = "t"
CHANNEL_AXIS = "c"
POSE_AXIS = "pose"  # the ego_pose site's x, y, heading (its own name: other sites' channel axes have other sizes)

_AXIS_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_ACCESSOR = re.compile(r"\[([^\[\]]+)\]")
_PATH = re.compile(r"^[A-Za-z0-9_.]*$")

Key = str | int


class TapError(ValueError):
    """A tap, a site or a layout that cannot be used with this planner."""


@dataclass(frozen=True)
class Site:
    """One parsed site string.

    ``module`` is a path from ``named_modules()`` ("" is the planner itself),
    ``argument`` the keyword name or position of a call argument (None for the
    module's output), ``keys`` the accessors applied afterwards.
    """

    text: str
    module: str
    argument: str | int | None
    keys: tuple[Key, ...]

    @property
    def is_output(self) -> bool:
        return self.argument is None

    @classmethod
    def parse(cls, text: str) -> "Site":
        if not isinstance(text, str) or not text:
            raise TapError(f"a site must be a non-empty string, got {text!r}")
        head, bracket, tail = text.partition("[")
        tail = bracket + tail
        if _ACCESSOR.sub("", tail):
            raise TapError(
                f"site {text!r}: accessors must look like [key] or [0], found trailing {_ACCESSOR.sub('', tail)!r}"
            )
        keys: tuple[Key, ...] = tuple(int(k) if k.lstrip("-").isdigit() else k for k in _ACCESSOR.findall(tail))
        module, at, arg = head.partition("@")
        if not _PATH.match(module) or module.startswith(".") or module.endswith(".") or ".." in module:
            raise TapError(f"site {text!r}: {module!r} is not a module path like 'decoder.layers.3'")
        argument: str | int | None = None
        if at:
            if not arg:
                raise TapError(f"site {text!r}: '@' must be followed by an argument name or position")
            if arg.isdigit():
                argument = int(arg)
            elif _AXIS_NAME.match(arg):
                argument = arg
            else:
                raise TapError(f"site {text!r}: {arg!r} is neither an argument name nor a position")
        if module == "" and argument is None and not keys:
            raise TapError(f"site {text!r}: the planner's own output needs an accessor, e.g. '[trajectory]'")
        return cls(text=text, module=module, argument=argument, keys=keys)


@dataclass(frozen=True)
class Layout:
    """A named-axes layout such as ``"b r m d"``."""

    text: str
    axes: tuple[str, ...]

    @classmethod
    def parse(cls, text: str) -> "Layout":
        if not isinstance(text, str):
            raise TapError(f"a layout must be a string of axis names like 'b r m d', got {text!r}")
        axes = tuple(text.split())
        bad = [a for a in axes if not _AXIS_NAME.match(a)]
        if bad or not axes:
            raise TapError(f"layout {text!r}: axis names must be identifiers, found {bad or 'nothing'}")
        if len(set(axes)) != len(axes):
            raise TapError(f"layout {text!r} repeats an axis name")
        if axes[0] != BATCH_AXIS:
            raise TapError(f"layout {text!r}: the first axis must be the batch axis '{BATCH_AXIS}'")
        return cls(text=" ".join(axes), axes=axes)

    def sizes(self, role: str, site: str, shape: Sequence[int]) -> dict[str, int]:
        """Axis sizes of a captured tensor; raises naming the site if ndim differs."""
        if len(shape) != len(self.axes):
            raise TapError(
                f"site {role}={site!r}: layout '{self.text}' has {len(self.axes)} axes "
                f"({', '.join(self.axes)}) but the captured tensor has shape {tuple(shape)}"
            )
        return dict(zip(self.axes, (int(s) for s in shape)))


@dataclass(frozen=True)
class Binding:
    """A role's site together with its layout."""

    site: Site
    layout: Layout

    def to_json(self) -> list[str]:
        return [self.site.text, self.layout.text]


ROLES = ("planning", "queries", "scene", "scene_mask", "query_mask", "keys", "trajectory", "score", "ego_pose")


def _binding(role: str, value: Any) -> Binding | None:
    if value is None:
        return None
    if isinstance(value, Binding):
        return value
    if isinstance(value, Sequence) and not isinstance(value, str) and len(value) == 2:
        return Binding(Site.parse(value[0]), Layout.parse(value[1]))
    raise TapError(f"tap role {role!r}: expected (site, layout) such as ('decoder', 'b r m d'), got {value!r}")


@dataclass(frozen=True)
class Tap:
    """Where the planner keeps the tensors the adapter needs.

    Every role is given as ``(site, layout)``.

    planning    the planning embedding, (b, *query axes, d); required. It is
                replaced by the adapter's output, so the planner's heads that
                run after it decode the adapted embedding.
    queries     the spatial queries Q0 of the same layout; default: planning.
    scene       scene tokens, "b n d"; without it the decoder has no cross-attention.
    scene_mask  their padding mask, "b n", True = padding (torch's key_padding_mask).
    query_mask  padding over some query axes, e.g. "b r", True = padding.
    keys        integer ids over one query axis (e.g. "b r", reference-line ids);
                past slots are re-ordered along that axis so that ids match.
    trajectory  the planned trajectories, e.g. "b r m t c"; for losses and selection.
    score       their scores, e.g. "b r m".
    ego_pose    each row's ego pose (x, y, heading) in a frame fixed for the stream
                (the world's), "b pose" with 3 values, e.g. ("@0[ego_pose]", "b pose"): an
                entry of the planner's input batch. Read only by adapters with
                STConfig.slot_motion (stplug.motion).
    unaligned   query axes that do not correspond from one frame to the next
                (e.g. random samples); pooled by the mean per frame before fusion.
    trajectory_channels  names of the trajectory channels, e.g. "x y cos sin vx vy";
                "x y" are required by the losses; "heading" or "cos sin" are
                optional (else the heading comes from the path).
    """

    planning: Binding
    queries: Binding | None = None
    scene: Binding | None = None
    scene_mask: Binding | None = None
    query_mask: Binding | None = None
    keys: Binding | None = None
    trajectory: Binding | None = None
    score: Binding | None = None
    ego_pose: Binding | None = None
    unaligned: tuple[str, ...] = field(default=())
    trajectory_channels: str = "x y"

    def __init__(
        self,
        planning: Any,
        queries: Any = None,
        scene: Any = None,
        scene_mask: Any = None,
        query_mask: Any = None,
        keys: Any = None,
        trajectory: Any = None,
        score: Any = None,
        ego_pose: Any = None,
        unaligned: Sequence[str] = (),
        trajectory_channels: str = "x y",
    ) -> None:
        values = dict(
            planning=planning,
            queries=queries,
            scene=scene,
            scene_mask=scene_mask,
            query_mask=query_mask,
            keys=keys,
            trajectory=trajectory,
            score=score,
            ego_pose=ego_pose,
        )
        for role, value in values.items():
            object.__setattr__(self, role, _binding(role, value))
        if self.planning is None:
            raise TapError("a Tap needs a planning site, e.g. planning=('decoder', 'b r m d')")
        object.__setattr__(self, "unaligned", tuple(unaligned))
        object.__setattr__(self, "trajectory_channels", " ".join(trajectory_channels.split()))
        self._validate()

    # ----------------------------------------------------------------- checks
    @property
    def query_axes(self) -> tuple[str, ...]:
        """The planning layout's axes between batch and feature, e.g. ('r', 'm')."""
        return self.planning.layout.axes[1:-1]

    @property
    def aligned_axes(self) -> tuple[str, ...]:
        return tuple(a for a in self.query_axes if a not in self.unaligned)

    @property
    def mode_axes(self) -> tuple[str, ...]:
        """Trajectory/score axes between batch and time: the candidate modes."""
        if self.score is not None:
            return self.score.layout.axes[1:]
        if self.trajectory is not None:
            return self.trajectory.layout.axes[1:-2]
        return ()

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(self.trajectory_channels.split())

    def _validate(self) -> None:
        plan = self.planning.layout.axes
        if len(plan) < 2 or plan[-1] != FEATURE_AXIS:
            raise TapError(
                f"planning layout '{self.planning.layout.text}' must start with '{BATCH_AXIS}' and end "
                f"with the feature axis '{FEATURE_AXIS}', e.g. 'b r m d', 'b k d' or 'b d'"
            )
        if self.queries is not None and self.queries.layout.axes != plan:
            raise TapError(
                f"queries layout '{self.queries.layout.text}' must equal the planning layout "
                f"'{self.planning.layout.text}'"
            )
        scene_axes = self.scene.layout.axes if self.scene is not None else None
        if scene_axes is not None and (len(scene_axes) != 3 or scene_axes[-1] != FEATURE_AXIS):
            raise TapError(f"scene layout '{self.scene.layout.text}' must be 'b <tokens> d', e.g. 'b n d'")
        if self.scene_mask is not None:
            if self.scene is None:
                raise TapError("scene_mask given without a scene site")
            if self.scene_mask.layout.axes != self.scene.layout.axes[:2]:
                raise TapError(
                    f"scene_mask layout '{self.scene_mask.layout.text}' must be the scene's axes without "
                    f"'{FEATURE_AXIS}': '{' '.join(self.scene.layout.axes[:2])}'"
                )
        for role in ("query_mask", "keys"):
            binding: Binding | None = getattr(self, role)
            if binding is None:
                continue
            extra = [a for a in binding.layout.axes[1:] if a not in self.query_axes]
            if extra:
                raise TapError(
                    f"{role} layout '{binding.layout.text}' uses axes {extra} that the planning layout "
                    f"'{self.planning.layout.text}' does not have"
                )
        if self.keys is not None:
            key_axes = self.keys.layout.axes[1:]
            if len(key_axes) != 1 or key_axes[0] in self.unaligned:
                raise TapError(
                    f"keys layout '{self.keys.layout.text}' must name exactly one aligned query axis, e.g. 'b r'"
                )
        bad = [a for a in self.unaligned if a not in self.query_axes]
        if bad:
            raise TapError(f"unaligned axes {bad} are not query axes of '{self.planning.layout.text}'")
        if self.trajectory is not None:
            traj = self.trajectory.layout.axes
            if len(traj) < 3 or traj[-2:] != (TIME_AXIS, CHANNEL_AXIS):
                raise TapError(
                    f"trajectory layout '{self.trajectory.layout.text}' must end with "
                    f"'{TIME_AXIS} {CHANNEL_AXIS}' (time steps, channels), e.g. 'b r m t c'"
                )
            if "x" not in self.channels or "y" not in self.channels:
                raise TapError(f"trajectory_channels {self.trajectory_channels!r} must name 'x' and 'y'")
        if self.ego_pose is not None and self.ego_pose.layout.axes != (BATCH_AXIS, POSE_AXIS):
            raise TapError(
                f"ego_pose layout '{self.ego_pose.layout.text}' must be '{BATCH_AXIS} {POSE_AXIS}' "
                "(one pose x, y, heading per row)"
            )
        if self.score is not None and self.trajectory is not None:
            if self.score.layout.axes[1:] != self.trajectory.layout.axes[1:-2]:
                raise TapError(
                    f"score layout '{self.score.layout.text}' must have the trajectory's mode axes "
                    f"'{' '.join(self.trajectory.layout.axes[:-2])}'"
                )

    # ------------------------------------------------------------ (de)serialise
    def bindings(self) -> dict[str, Binding]:
        return {role: getattr(self, role) for role in ROLES if getattr(self, role) is not None}

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {role: b.to_json() for role, b in self.bindings().items()}
        out["unaligned"] = list(self.unaligned)
        out["trajectory_channels"] = self.trajectory_channels
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Tap":
        known = set(ROLES) | {"unaligned", "trajectory_channels"}
        unknown = set(data) - known
        if unknown:
            raise TapError(f"unknown tap fields {sorted(unknown)}; known: {sorted(known)}")
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()})

    def replace(self, **changes: Any) -> "Tap":
        current = {role: getattr(self, role) for role in ROLES}
        current.update(unaligned=self.unaligned, trajectory_channels=self.trajectory_channels)
        current.update(changes)
        return Tap(**current)

    def __repr__(self) -> str:
        parts = ", ".join(f"{role}={b.site.text!r}:{b.layout.text!r}" for role, b in self.bindings().items())
        return f"Tap({parts})"
