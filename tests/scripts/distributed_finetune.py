"""Run by tests/test_distributed.py under torchrun: fine-tune a toy and save the result.

Usage: torchrun --standalone --nproc_per_node=N distributed_finetune.py OUT_DIR
Each rank passes its own checkpoint folder (OUT_DIR/rank<r>), so the test can
see that only rank 0 wrote anything; rank 0 also saves the adapter weights.
"""

import os
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

import stplug
from stplug.toys import TINY, TOYS, examples

EPOCHS = 2
BATCH = 8
EXAMPLES = 32


def train(checkpoint_dir: Path | None) -> stplug.STModel:
    toy = TOYS["pluto"]
    torch.manual_seed(0)
    model = stplug.attach(toy.build(TINY), toy.tap(TINY), stplug.STConfig(dropout=0.0))
    data = examples(toy, TINY, EXAMPLES, seed=1)
    stplug.finetune(model, data, epochs=EPOCHS, batch_size=BATCH, checkpoint_dir=checkpoint_dir, progress=False)
    return model


if __name__ == "__main__":
    torch.set_num_threads(1)
    out = Path(sys.argv[1])
    rank = int(os.environ.get("RANK", "0"))
    model = train(out / f"rank{rank}")
    if rank == 0:
        save_file({k: v.contiguous() for k, v in model.adapter_state_dict().items()}, str(out / "weights.safetensors"))
    print(f"rank {rank}: finished", flush=True)  # the test reads it: a failure after this is in the exit
