"""The frozen encoder's outputs, computed once per sample for fine-tuning.

With the backbone frozen, its scene encoding of a sample never changes, so it is
computed once and kept (in memory, and as safetensors shards under the cache
directory, keyed by the weights' and the samples' fingerprints, each shard carrying its key, row count, a digest
of the inputs it encodes and a checksum, all checked on every read: a shard that does not match is recomputed,
with one line on stderr naming it); the model then
skips its encoder for batches that carry it (PlutoPlanner.forward). Past frames
used for history by replay get their encodings too (stplug.recipes.frozen_frames
then computes their planning frames once).
"""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save as save_bytes
from torch.utils.data import default_collate

from stplug.training.devices import module_device, move_to
from stplug.utils import cache_dir, write_file_atomic

from .model import PlutoPlanner

ENCODE_BATCH = 64
SHARD = 512  # samples per cache file
SHARD_FORMAT = "1"  # of a shard's metadata: what it was computed from, checked on every read


def _fingerprint(planner: PlutoPlanner, samples: Sequence[Mapping[str, Any]]) -> str:
    h = hashlib.sha256()
    for name, tensor in sorted(planner.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().numpy().tobytes())
    h.update(str(len(samples)).encode())
    for sample in samples:  # every one: examples that differ in a few rows only (another perception) differ here
        h.update(sample["target"].numpy().tobytes())  # type: ignore[union-attr]
        views = [("inputs", sample["inputs"])] + [(f"past{o}", v) for o, v in sorted(sample.get("past", {}).items())]
        for name, inputs in views:  # what is encoded, not only the targets: past views in another frame differ
            h.update(name.encode())
            for key in sorted(inputs):  # type: ignore[call-overload]
                h.update(key.encode())
                h.update(inputs[key].numpy().tobytes())  # type: ignore[index]
    return h.hexdigest()[:20]


@torch.no_grad()
def _encode(planner: PlutoPlanner, inputs: list[Mapping[str, torch.Tensor]]) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Each input's encoding and mask, computed where the planner is and kept on the CPU with the samples."""
    device = module_device(planner)
    out = []
    for start in range(0, len(inputs), ENCODE_BATCH):
        enc, mask = planner.encode(move_to(default_collate(inputs[start : start + ENCODE_BATCH]), device))
        out += list(zip(enc.cpu(), mask.cpu()))
    return out


def _inputs_digest(inputs: Sequence[Mapping[str, torch.Tensor]]) -> str:
    """A digest of exactly what a shard encodes: every row's input tensors, in order."""
    h = hashlib.sha256()
    for row in inputs:
        for key in sorted(row):
            h.update(key.encode())
            h.update(row[key].numpy().tobytes())
    return h.hexdigest()


def _tensors_digest(encoding: torch.Tensor, mask: torch.Tensor) -> str:
    return hashlib.sha256(encoding.numpy().tobytes() + mask.numpy().tobytes()).hexdigest()


def _write_shard(file: Any, key: str, inputs_digest: str, chunk: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
    encoding = torch.stack([e for e, _ in chunk]).contiguous()
    mask = torch.stack([m for _, m in chunk]).contiguous()
    metadata = {"format": SHARD_FORMAT, "key": key, "rows": str(len(chunk)), "inputs": inputs_digest,
                "sha256": _tensors_digest(encoding, mask)}  # fmt: skip
    write_file_atomic(file, save_bytes({"encoding": encoding, "mask": mask}, metadata=metadata))


def _read_shard(file: Any, key: str, inputs_digest: str, rows: int) -> list[tuple[torch.Tensor, torch.Tensor]] | None:
    """The shard's rows, or None (with one line on stderr naming the file and why) when it is not exactly what
    these rows of these samples encode: unreadable, another key, row count or inputs, or a wrong checksum."""
    try:
        with safe_open(str(file), framework="pt") as reader:
            metadata = reader.metadata() or {}
            encoding, mask = reader.get_tensor("encoding"), reader.get_tensor("mask")
    except Exception as err:  # noqa: BLE001 - any unreadable shard is recomputed
        problem = f"unreadable ({type(err).__name__})"
    else:
        expected = {"format": SHARD_FORMAT, "key": key, "rows": str(rows), "inputs": inputs_digest}
        wrong = [name for name, value in expected.items() if metadata.get(name) != value]
        if (
            not wrong
            and len(encoding) == len(mask) == rows
            and metadata.get("sha256") == _tensors_digest(encoding, mask)
        ):
            return list(zip(encoding, mask))
        problem = f"its {', '.join(wrong)} do not match" if wrong else "its checksum or rows do not match"
    print(f"stplug: encoder cache file {file} was broken ({problem}); recomputing it", file=sys.stderr)
    return None


def _set_past(sample: dict[str, Any], offset: int, inputs: Any) -> None:
    """Replace one past frame of a sample (a shallow copy: the caller's samples are not changed)."""
    sample["past"] = {**sample["past"], offset: inputs}


def with_encodings(
    planner: PlutoPlanner, samples: Sequence[Mapping[str, Any]], use_disk: bool = True
) -> list[dict[str, Any]]:
    """Samples whose inputs (and past inputs) carry the frozen encoder's output."""
    if planner.training:
        raise RuntimeError("encodings are cached from the frozen planner in eval mode; call planner.eval() first")
    key = _fingerprint(planner, samples)
    folder = cache_dir("encodings", key) if use_disk else None
    keys = [("inputs", None)] + [("past", o) for o in sorted({o for s in samples for o in s.get("past", {})})]
    result = [dict(s) for s in samples]
    for field, offset in keys:
        name = field if offset is None else f"past{offset}"
        have = [i for i, s in enumerate(samples) if (offset is None or offset in s.get("past", {}))]
        encoded: list[tuple[torch.Tensor, torch.Tensor]] = []
        for start in range(0, len(have), SHARD):
            rows = have[start : start + SHARD]
            file = folder / f"{name}-{start // SHARD:05d}.safetensors" if folder is not None else None
            inputs = [samples[i]["inputs"] if offset is None else samples[i]["past"][offset] for i in rows]
            digest = _inputs_digest(inputs) if file is not None else ""
            if file is not None and file.is_file():
                cached = _read_shard(file, key, digest, len(rows))
                if cached is not None:
                    encoded += cached
                    continue
            chunk = _encode(planner, inputs)
            if file is not None:
                _write_shard(file, key, digest, chunk)
            encoded += chunk
        for i, (enc, mask) in zip(have, encoded):
            if offset is None:
                result[i]["inputs"] = dict(samples[i]["inputs"], encoding=enc, encoding_mask=mask)
            else:
                _set_past(result[i], offset, dict(samples[i]["past"][offset], encoding=enc, encoding_mask=mask))
    return result


__all__ = ["with_encodings"]
