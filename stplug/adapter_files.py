"""Adapter folders: ``adapter_config.json`` + ``adapter.safetensors``.

The config holds the STConfig, the Tap, the stplug version, a fingerprint of
the backbone (every parameter's shape in the tapped modules, and a digest of
its frozen weights: other shapes are an error, other weights a warning), the
SHA-256 of the weights file and the SHA-256 of the config's own
content (format 2), so an edited config is caught like corrupt weights; the
weights file holds adapter parameters only (plus train_modules copies).
A folder is written into a temporary sibling and renamed into place, so an
interrupted save never leaves a half-written adapter and never loses the
previous one.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors_bytes
from safetensors.torch import save as save_safetensors_bytes
from torch import Tensor, nn

from .config import STConfig
from .tap import Tap
from .utils.atomic import atomic_folder, fsync_write, recover_folder
from .utils.digests import update_digest
from .version import __version__

CONFIG_NAME = "adapter_config.json"
WEIGHTS_NAME = "adapter.safetensors"
FORMAT_VERSION = 2  # 2: config_sha256 and per-parameter shapes in the fingerprint
READABLE_FORMATS = (1, 2)
_COVERED = ("format", "config", "tap", "fingerprint", "weights_sha256")  # what config_sha256 covers


class AdapterFileWarning(UserWarning):
    """An adapter folder was recovered from an interrupted save, or is of an older, less checked format."""


class PlannerWeightsWarning(UserWarning):
    """An adapter is loaded onto a planner of the right shapes whose frozen weights are not the ones it was
    fine-tuned on (another phase-1 run, or a new release of shipped weights): it loads, but what it learned
    was learned against other embeddings."""


class AdapterFileError(ValueError):
    """An adapter folder that is missing, corrupt, or made for another planner."""


class Adapted(Protocol):
    """What an adapter folder is written from (an STModel; stplug.model owns the class)."""

    planner: nn.Module
    tap: Tap
    config: STConfig
    d_model: int
    scene_dim: int | None

    def adapter_state_dict(self) -> dict[str, Tensor]: ...


@dataclass(frozen=True)
class SavedAdapter:
    """The verified contents of an adapter folder."""

    folder: Path
    config: STConfig
    tap: Tap
    fingerprint: dict[str, Any]
    state: dict[str, Tensor]


# ---------------------------------------------------------------- fingerprint
def _module_summary(module: nn.Module) -> dict[str, Any]:
    shapes = {name: list(p.shape) for name, p in module.named_parameters()}
    return {"parameters": sum(p.numel() for p in module.parameters()), "shapes": shapes}


def _in_modules(name: str, paths: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in paths)


def _frozen_state(planner: nn.Module, trained: tuple[str, ...]) -> dict[str, Tensor]:
    """The planner's parameters and buffers outside the module paths ``trained``: what its weights digest covers."""
    return {name: t for name, t in planner.state_dict().items() if not _in_modules(name, trained)}


def frozen_weights_digest(planner: nn.Module, trained: tuple[str, ...] = ()) -> str:
    """SHA-256 of the planner's parameters and buffers (names, dtypes, shapes and values), leaving out those
    under the module paths ``trained``: for train_modules the adapter runs its own copies (saved in its file),
    so the planner's originals there do not change what the adapted model computes."""
    h = hashlib.sha256()
    update_digest(h, _frozen_state(planner, trained))
    return h.hexdigest()


def legacy_frozen_weights_digest(planner: nn.Module, trained: tuple[str, ...] = ()) -> str:
    """The digest of an older adapter-file layout, still accepted on load: per tensor in sorted name order,
    "name:dtype:[shape]" then its raw bytes. Adapter files of that layout record their ``planner_sha256`` in
    this form; load_adapter compares it too, so that an adapter on the very weights it was fine-tuned on does
    not warn only because its file records the older digest."""
    h = hashlib.sha256()
    for name, tensor in sorted(_frozen_state(planner, trained).items()):
        value = tensor.detach().contiguous().cpu()
        h.update(f"{name}:{value.dtype}:{list(value.shape)}".encode())
        h.update(value.reshape(-1).view(torch.uint8).numpy().tobytes() if value.numel() else b"")
    return h.hexdigest()


def fingerprint(model: Adapted) -> dict[str, Any]:
    """What the adapter assumes of its backbone: class, feature sizes, tapped modules' parameter shapes, and
    the digest of its frozen weights (``planner_sha256``; a difference is a PlannerWeightsWarning, not an error)."""
    paths = {b.site.module for b in model.tap.bindings().values() if b.site.module}
    paths |= set(model.config.train_modules)
    modules = dict(model.planner.named_modules())
    return {
        "planner": type(model.planner).__qualname__,
        "d_model": model.d_model,
        "scene_dim": model.scene_dim,
        "modules": {p: _module_summary(modules[p]) for p in sorted(paths)},
        "planner_sha256": frozen_weights_digest(model.planner, tuple(model.config.train_modules)),
    }


def planner_weights_difference(
    saved: dict[str, Any], found: dict[str, Any], legacy: Callable[[], str] | None = None
) -> str | None:
    """A sentence when both fingerprints name frozen-weight digests and they differ (a file that records no
    digest: nothing to compare). ``legacy``: the planner's digest in the older layout's scheme
    (legacy_frozen_weights_digest), computed only when the digests differ; a file that recorded that one
    is on the same weights."""
    a, b = saved.get("planner_sha256"), found.get("planner_sha256")
    if a is None or b is None or a == b:
        return None
    if legacy is not None and legacy() == a:
        return None
    return (
        f"the planner's frozen weights (sha256 {str(b)[:12]}...) are not the ones the adapter was fine-tuned on "
        f"(sha256 {str(a)[:12]}...); it loads, but fine-tune it again for these weights"
    )


def _first_shape_difference(saved: dict[str, Any], found: dict[str, Any]) -> str:
    """'parameter X has shape A in the adapter's planner, B here' for the first parameter that differs."""
    a, b = saved.get("shapes"), found.get("shapes")
    if not (isinstance(a, dict) and isinstance(b, dict)):  # format 1 stored a digest only
        return f"adapter made for {saved}, this planner has {found}"
    for name in list(a) + [n for n in b if n not in a]:
        if name not in b:
            return f"parameter {name!r} (shape {tuple(a[name])}) is missing in this planner"
        if name not in a:
            return f"parameter {name!r} (shape {tuple(b[name])}) was not in the adapter's planner"
        if list(a[name]) != list(b[name]):
            return f"parameter {name!r} has shape {tuple(a[name])} in the adapter's planner, {tuple(b[name])} here"
    return f"adapter made for {saved.get('parameters')} parameters, this planner has {found.get('parameters')}"


def fingerprint_differences(saved: dict[str, Any], found: dict[str, Any]) -> list[str]:
    diffs = []
    for key in ("planner", "d_model", "scene_dim"):
        if saved.get(key) != found.get(key):
            diffs.append(f"{key}: adapter made for {saved.get(key)!r}, this planner has {found.get(key)!r}")
    saved_modules, found_modules = saved.get("modules", {}), found.get("modules", {})
    for path in sorted(set(saved_modules) | set(found_modules)):
        a, b = saved_modules.get(path), found_modules.get(path)
        if a is None or b is None:
            diffs.append(f"module {path!r}: adapter made for {a}, this planner has {b}")
        elif a != b:
            diffs.append(f"module {path!r}: {_first_shape_difference(a, b)}")
    return diffs


def _config_digest(data: dict[str, Any]) -> str:
    covered = {k: data[k] for k in _COVERED}
    return hashlib.sha256(json.dumps(covered, sort_keys=True).encode()).hexdigest()


# ------------------------------------------------------------------ save/load
def write_adapter_files(model: Adapted, folder: Path) -> None:
    """Write adapter_config.json and adapter.safetensors into an existing folder."""
    state = {k: v.detach().contiguous().cpu() for k, v in model.adapter_state_dict().items()}
    weights = save_safetensors_bytes(state, metadata={"format": "stplug-adapter", "version": __version__})
    config = {
        "format": FORMAT_VERSION,
        "stplug_version": __version__,
        "config": model.config.to_dict(),
        "tap": model.tap.to_dict(),
        "fingerprint": fingerprint(model),
        "weights_sha256": hashlib.sha256(weights).hexdigest(),
    }
    config["config_sha256"] = _config_digest(config)
    fsync_write(folder / WEIGHTS_NAME, weights)
    fsync_write(folder / CONFIG_NAME, json.dumps(config, indent=2, sort_keys=True).encode())


def save_adapter(model: Adapted, path: str | os.PathLike[str]) -> Path:
    """Write the adapter folder atomically; returns its path. A symbolic link to a folder stays a link: the
    folder it points to is the one replaced."""
    target = Path(path).resolve() if Path(path).is_symlink() else Path(path)
    with atomic_folder(target, {CONFIG_NAME, WEIGHTS_NAME}) as tmp:
        write_adapter_files(model, tmp)
    return Path(path)


def _is_sha256(value: object) -> bool:
    return isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value)


def read_adapter_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The parsed adapter_config.json of an adapter folder (validated, its checksum verified)."""
    folder = Path(path)
    for line in recover_folder(folder):
        if not line.startswith("removed"):
            warnings.warn(line, AdapterFileWarning, stacklevel=3)
    file = folder / CONFIG_NAME
    if not file.is_file():
        raise AdapterFileError(f"{folder} is not an adapter folder: {CONFIG_NAME} not found")
    try:
        data = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise AdapterFileError(f"{file} is not valid JSON ({err})") from err
    needed = set(_COVERED)
    if not isinstance(data, dict) or not needed <= set(data):
        found = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise AdapterFileError(f"{file} lacks fields {sorted(needed - set(found))}; found {found}")
    if data["format"] not in READABLE_FORMATS:
        raise AdapterFileError(
            f"{file} has format {data['format']!r}; this stplug reads formats {list(READABLE_FORMATS)}"
        )
    kinds = {"config": dict, "tap": dict, "fingerprint": dict}
    wrong = [
        f"{k} is {type(data[k]).__name__}, expected {t.__name__}"
        for k, t in kinds.items()
        if not isinstance(data[k], t)
    ]
    if not _is_sha256(data["weights_sha256"]):
        wrong.append(f"weights_sha256 is {data['weights_sha256']!r}, expected 64 hex digits")
    if isinstance(data["fingerprint"], dict) and not isinstance(data["fingerprint"].get("modules", {}), dict):
        wrong.append(f"fingerprint.modules is {type(data['fingerprint']['modules']).__name__}, expected dict")
    if wrong:
        raise AdapterFileError(f"{file} is malformed: " + "; ".join(wrong))
    if data["format"] >= 2:
        digest = _config_digest(data)
        if data.get("config_sha256") != digest:
            raise AdapterFileError(
                f"{file} was edited or is corrupt: its content has sha256 {digest[:12]}..., the file records "
                f"{str(data.get('config_sha256'))[:12]}... (config, tap, fingerprint and weights hash are covered)"
            )
    else:
        warnings.warn(
            f"{file} is of format 1 (an older stplug): its config is not covered by a checksum; re-save it to get one",
            AdapterFileWarning,
            stacklevel=3,
        )
    return data


SAVE_WAIT_S = 5.0  # s a reader waits for another process's save of the same folder to finish
SAVE_POLL_S = 0.02  # s between its tries


def _save_in_progress(folder: Path) -> bool:
    """Whether a save of ``folder`` is under way (its swap's temporary or old folder beside it)."""
    prefixes = (f".{folder.name}.tmp-", f".{folder.name}.old-")
    return folder.parent.is_dir() and any(p.name.startswith(prefixes) for p in folder.parent.iterdir())


def read_adapter(path: str | os.PathLike[str]) -> SavedAdapter:
    """Read and verify an adapter folder (config fields, weights' SHA-256, readable safetensors).

    Raises AdapterFileError naming the file for a missing or corrupt folder;
    ``stplug.load_adapter`` attaches what it returns to a planner. A reader that meets another process's save
    of the same folder (between its two renames the folder is absent, and a read may see the old config beside
    the new weights) tries again until the save is done, up to SAVE_WAIT_S: it sees the old folder or the new one,
    whole, never a half.
    """
    folder = Path(path)
    deadline = time.monotonic() + SAVE_WAIT_S
    while True:
        before = _identity(folder)
        try:
            return _read_adapter_once(folder)
        except (AdapterFileError, OSError) as err:
            replaced = _identity(folder) != before  # a save swapped the folder while it was being read
            if not (replaced or _save_in_progress(folder)) or time.monotonic() > deadline:
                if isinstance(err, AdapterFileError):
                    raise
                raise AdapterFileError(f"{folder} cannot be read ({type(err).__name__}: {err})") from err
            time.sleep(SAVE_POLL_S)


def _identity(folder: Path) -> tuple[int, int] | None:
    """The folder's inode and change time: another save puts a new folder in its place."""
    try:
        stat = folder.stat()
    except OSError:
        return None
    return stat.st_ino, stat.st_ctime_ns


def _read_adapter_once(folder: Path) -> SavedAdapter:
    data = read_adapter_config(folder)
    weights_file = folder / WEIGHTS_NAME
    if not weights_file.is_file():
        raise AdapterFileError(f"{folder}: {WEIGHTS_NAME} not found")
    blob = weights_file.read_bytes()
    digest = hashlib.sha256(blob).hexdigest()
    if digest != data["weights_sha256"]:
        raise AdapterFileError(
            f"{weights_file} is corrupt or does not belong to this config: sha256 {digest[:12]}..., "
            f"the config expects {data['weights_sha256'][:12]}..."
        )
    try:
        state = load_safetensors_bytes(blob)
    except (SafetensorError, ValueError) as err:
        raise AdapterFileError(f"{weights_file} is not a readable safetensors file ({err})") from err
    try:
        config, tap = STConfig.from_dict(data["config"]), Tap.from_dict(data["tap"])
    except (TypeError, ValueError, KeyError) as err:  # ConfigError and TapError are ValueErrors
        raise AdapterFileError(f"{folder / CONFIG_NAME}: its config or tap cannot be read ({err})") from err
    return SavedAdapter(folder, config, tap, data["fingerprint"], state)
