"""Fine-tuning: the loop, its schedule, progress bar and torch.distributed glue."""

from .finetune import FinetuneResult, epoch_batches, finetune, move_to

__all__ = ["FinetuneResult", "epoch_batches", "finetune", "move_to"]
