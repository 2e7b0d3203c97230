"""The frozen encoder's outputs, computed once per sample for fine-tuning.

With the backbone frozen, its scene encoding of a sample never changes, so it is
computed once and kept (in memory, and as safetensors shards under the cache
directory, keyed by the weights and every shard's inputs digest, each shard carrying its key, row count, a digest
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


# (past offset, None for the present inputs; file index; the sample rows it holds; their inputs)
Shard = tuple[int | None, int, list[int], list[Mapping[str, torch.Tensor]]]


def _shard_name(offset: int | None, index: int) -> str:
    return f"{'inputs' if offset is None else f'past{offset}'}-{index:05d}"


def _shards(samples: Sequence[Mapping[str, Any]]) -> list[Shard]:
    """What the cache holds, shard by shard: the present inputs, then each past offset's, SHARD rows a file."""
    offsets = sorted({o for s in samples for o in s.get("past", {})})
    out = []
    for offset in [None, *offsets]:
        have = [i for i, s in enumerate(samples) if offset is None or offset in s.get("past", {})]
        for start in range(0, len(have), SHARD):
            rows = have[start : start + SHARD]
            inputs = [samples[i]["inputs"] if offset is None else samples[i]["past"][offset] for i in rows]
            out.append((offset, start // SHARD, rows, inputs))
    return out


def _cache_key(planner: PlutoPlanner, shards: Sequence[Shard], digests: Sequence[str]) -> str:
    """The cache folder's name: the weights, and every shard's rows and inputs digest (every example counts)."""
    h = hashlib.sha256()
    for name, tensor in sorted(planner.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().numpy().tobytes())
    for (offset, index, rows, _), digest in zip(shards, digests):
        h.update(f"{_shard_name(offset, index)}/{rows}/{digest}".encode())
    return h.hexdigest()[:20]


def _fingerprint(planner: PlutoPlanner, samples: Sequence[Mapping[str, Any]]) -> str:
    """The cache key of ``samples`` on ``planner``'s weights."""
    shards = _shards(samples)
    return _cache_key(planner, shards, [_inputs_digest(inputs) for *_, inputs in shards])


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
    shards = _shards(samples)
    digests = [_inputs_digest(inputs) for *_, inputs in shards] if use_disk else [""] * len(shards)
    key = _cache_key(planner, shards, digests) if use_disk else ""
    folder = cache_dir("encodings", key) if use_disk else None
    result = [dict(s) for s in samples]
    for (offset, index, rows, inputs), digest in zip(shards, digests):
        file = folder / f"{_shard_name(offset, index)}.safetensors" if folder is not None else None
        chunk = _read_shard(file, key, digest, len(rows)) if file is not None and file.is_file() else None
        if chunk is None:
            chunk = _encode(planner, inputs)
            if file is not None:
                _write_shard(file, key, digest, chunk)
        for i, (enc, mask) in zip(rows, chunk):
            if offset is None:
                result[i]["inputs"] = dict(samples[i]["inputs"], encoding=enc, encoding_mask=mask)
            else:
                _set_past(result[i], offset, dict(samples[i]["past"][offset], encoding=enc, encoding_mask=mask))
    return result


__all__ = ["with_encodings"]
