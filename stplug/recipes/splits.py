"""The scenario splits: which scenario seeds (per type) each use takes, frozen here once for every command.

train        100-111  the training logs of the shipped Pluto-like weights and the default fine-tuning data
                      (a backbone may name its own, Backbone.train_seeds)
validation   300-309  where configurations are chosen (``stplug ablate``'s default)
development  0-9      the scenarios the shipped defaults were chosen on, scored many times: for the demo, examples
                      and quick looks, not a held-out estimate
test         500-509  held out: scored once per release and never to decide (``stplug ablate --split test``); with the 14
                      scenario types, 140 scenarios per condition
"""

from __future__ import annotations

SPLITS: dict[str, str] = {
    "train": "100-111",
    "validation": "300-309",
    "development": "0-9",
    "test": "500-509",
}
TRAIN_SEEDS = SPLITS["train"]
VALIDATION_SEEDS = SPLITS["validation"]
DEVELOPMENT_SEEDS = SPLITS["development"]
TEST_SEEDS = SPLITS["test"]
