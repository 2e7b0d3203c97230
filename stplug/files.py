"""Adapter folders: ``adapter_config.json`` + ``adapter.safetensors``.

The config holds the STConfig, the Tap, the stplug version, a fingerprint of
the backbone's relevant shapes and the SHA-256 of the weights file; the
weights file holds adapter parameters only (plus train_modules copies).
A folder is written into a temporary sibling and renamed into place, so an
interrupted save never leaves a half-written adapter and never loses the
previous one.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors_bytes
from safetensors.torch import save as save_safetensors_bytes
from torch import nn

from .config import STConfig
from .model import STModel, attach
from .tap import Tap
from .version import __version__

CONFIG_NAME = "adapter_config.json"
WEIGHTS_NAME = "adapter.safetensors"
FORMAT_VERSION = 1


class AdapterFileError(ValueError):
    """An adapter folder that is missing, corrupt, or made for another planner."""


# ------------------------------------------------------------------ atomic io
def _fsync_write(path: Path, data: bytes) -> None:
    with open(path, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())


def write_file_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        _fsync_write(tmp, data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


@contextmanager
def atomic_folder(path: str | os.PathLike[str], allowed: set[str]) -> Iterator[Path]:
    """Yield a fresh temporary folder that replaces ``path`` when the block succeeds.

    An existing ``path`` is replaced only if it holds nothing but ``allowed``
    names (an earlier save), so unrelated files are never deleted.
    """
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise FileExistsError(f"{path} exists and is not a folder")
        foreign = sorted(p.name for p in path.iterdir() if p.name not in allowed)
        if foreign:
            raise FileExistsError(f"{path} holds other files ({foreign[:5]}); refusing to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    token = uuid.uuid4().hex[:8]
    tmp = path.with_name(f".{path.name}.tmp-{token}")
    tmp.mkdir()
    try:
        yield tmp
        if path.exists():
            old = path.with_name(f".{path.name}.old-{token}")
            os.rename(path, old)
            os.rename(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


# ---------------------------------------------------------------- fingerprint
def _module_summary(module: nn.Module) -> dict[str, Any]:
    shapes = [f"{name}:{tuple(p.shape)}" for name, p in module.named_parameters()]
    digest = hashlib.sha1("\n".join(shapes).encode()).hexdigest()[:16]
    return {"parameters": sum(p.numel() for p in module.parameters()), "shapes": digest}


def fingerprint(model: STModel) -> dict[str, Any]:
    """What the adapter assumes of its backbone: class, feature sizes, tapped modules' shapes."""
    paths = {b.site.module for b in model.tap.bindings().values() if b.site.module}
    paths |= set(model.config.train_modules)
    modules = dict(model.planner.named_modules())
    return {
        "planner": type(model.planner).__qualname__,
        "d_model": model.d_model,
        "scene_dim": model.scene_dim,
        "modules": {p: _module_summary(modules[p]) for p in sorted(paths)},
    }


def _fingerprint_differences(saved: dict[str, Any], found: dict[str, Any]) -> list[str]:
    diffs = []
    for key in ("planner", "d_model", "scene_dim"):
        if saved.get(key) != found.get(key):
            diffs.append(f"{key}: adapter made for {saved.get(key)!r}, this planner has {found.get(key)!r}")
    saved_modules, found_modules = saved.get("modules", {}), found.get("modules", {})
    for path in sorted(set(saved_modules) | set(found_modules)):
        a, b = saved_modules.get(path), found_modules.get(path)
        if a != b:
            diffs.append(f"module {path!r}: adapter made for {a}, this planner has {b}")
    return diffs


# ------------------------------------------------------------------ save/load
def write_adapter_files(model: STModel, folder: Path) -> None:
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
    _fsync_write(folder / WEIGHTS_NAME, weights)
    _fsync_write(folder / CONFIG_NAME, json.dumps(config, indent=2, sort_keys=True).encode())


def save_adapter(model: STModel, path: str | os.PathLike[str]) -> Path:
    """Write the adapter folder atomically; returns its path."""
    with atomic_folder(path, {CONFIG_NAME, WEIGHTS_NAME}) as tmp:
        write_adapter_files(model, tmp)
    return Path(path)


def read_adapter_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The parsed adapter_config.json of an adapter folder (validated)."""
    folder = Path(path)
    file = folder / CONFIG_NAME
    if not file.is_file():
        raise AdapterFileError(f"{folder} is not an adapter folder: {CONFIG_NAME} not found")
    try:
        data = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise AdapterFileError(f"{file} is not valid JSON ({err})") from err
    needed = {"format", "config", "tap", "fingerprint", "weights_sha256"}
    if not isinstance(data, dict) or not needed <= set(data):
        found = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise AdapterFileError(f"{file} lacks fields {sorted(needed - set(found))}; found {found}")
    if data["format"] != FORMAT_VERSION:
        raise AdapterFileError(f"{file} has format {data['format']!r}; this stplug reads format {FORMAT_VERSION}")
    return data


def load_adapter(planner: nn.Module, path: str | os.PathLike[str], check_fingerprint: bool = True) -> STModel:
    """Attach the adapter saved at ``path`` to ``planner``; outputs equal the saved model's.

    Raises AdapterFileError for a missing or corrupt folder, or one made for a
    planner with other shapes (the message lists what differs). The loaded
    adapter is trainable, like a freshly attached one.
    """
    folder = Path(path)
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
    config = STConfig.from_dict(data["config"])
    tap = Tap.from_dict(data["tap"])
    saved = data["fingerprint"]
    model = attach(planner, tap, config)
    if check_fingerprint:
        diffs = _fingerprint_differences(saved, fingerprint(model))
        if diffs:
            model.unload()
            raise AdapterFileError(f"{folder} was saved for another planner: " + "; ".join(diffs))
    try:
        model.load_adapter_state_dict(state)
    except KeyError as err:
        model.unload()
        raise AdapterFileError(f"{folder}: {err.args[0]}") from err
    return model

