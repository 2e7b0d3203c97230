"""Your own planner with stplug: tap it, attach the adapter, fine-tune it, plan in closed loop, save and reload it."""

import tempfile

import torch
from einops import rearrange, repeat
from torch import Tensor, nn
from torch.utils.data import default_collate

import stplug
from stplug.testing import max_abs_diff

D, MODES, TOKENS = 32, 6, 10  # feature size, candidate trajectories, scene tokens
STEPS, DT_S, PAST_STEPS = 8, 0.1, 10  # a plan is STEPS points DT_S apart; the adapter's past slot is 10 steps (1 s) ago


class Planner(nn.Module):  # stands for your trained planner: it stays frozen, only the adapter learns
    def __init__(self) -> None:
        super().__init__()
        self.encoder, self.modes = nn.Linear(4, D), nn.Parameter(torch.randn(MODES, D))
        self.decoder = nn.TransformerDecoderLayer(D, nhead=4, dim_feedforward=2 * D, batch_first=True)
        self.trajectory, self.score = nn.Linear(D, STEPS * 2), nn.Linear(D, 1)

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        scene = self.encoder(batch["tokens"])  # (b, n, 4) -> (b, n, d)
        query = repeat(self.modes, "m d -> b m d", b=scene.shape[0])
        plan = self.decoder(tgt=query, memory=scene, memory_key_padding_mask=batch["mask"])  # (b, m, d)
        trajectory = rearrange(self.trajectory(plan), "b m (t c) -> b m t c", c=2)  # x, y in m
        return {"trajectory": trajectory, "score": self.score(plan).squeeze(-1)}  # (b, m, t, 2), (b, m)


def examples(n: int, seed: int) -> list[dict]:
    """Egos that accelerate: only the frame logged PAST_STEPS earlier tells how fast."""
    g = torch.Generator().manual_seed(seed)
    past_mps, accel_mps2 = 15 * torch.rand(n, generator=g), torch.randn(n, generator=g)
    now_mps, t_s = past_mps + accel_mps2 * PAST_STEPS * DT_S, torch.arange(1, STEPS + 1) * DT_S
    x_m = now_mps[:, None] * t_s + accel_mps2[:, None] * t_s**2 / 2  # (n, T)
    tokens = torch.randn(2, n, TOKENS, 4, generator=g)  # (frame now / past, n, N, 4)
    tokens[:, :, 0, 0] = torch.stack([now_mps, past_mps]) / 10  # token 0 is the ego: its speed / 10 first
    mask = torch.arange(TOKENS) >= torch.randint(2, TOKENS, (n, 1), generator=g)  # (n, N), True = padding
    return [
        {
            "inputs": {"tokens": tokens[0, i], "mask": mask[i]},  # what the planner is called with, unbatched
            "target": torch.stack([x_m[i], 0 * x_m[i]], -1),  # (T, 2): the expert's x, y in m
            "target_mask": torch.ones(STEPS, dtype=torch.bool),  # (T,): True = valid step
            "past": {-PAST_STEPS: {"tokens": tokens[1, i], "mask": mask[i]}},  # logged inputs, replayed as history
        }
        for i in range(n)
    ]


torch.manual_seed(0)
planner = Planner()
tap = stplug.Tap(
    planning=("decoder", "b m d"),  # the planning embedding: the adapter replaces it, the heads decode it
    queries=("decoder@tgt", "b m d"),
    scene=("encoder", "b n d"),
    scene_mask=("decoder@memory_key_padding_mask", "b n"),
    trajectory=("[trajectory]", "b m t c"),
    score=("[score]", "b m"),
    trajectory_channels="x y",
)
model = stplug.attach(planner, tap, stplug.STConfig(fusion="sum", interval=PAST_STEPS)).eval()  # eval: no dropout
model.print_trainable_parameters()
batch = default_collate(examples(4, seed=1))["inputs"]  # the planner's inputs for 4 scenes
at_init = max_abs_diff(model(batch), planner(batch))  # the planner alone is the backbone
print(f"before fine-tuning: max |wrapped - backbone| {at_init:.3g}")
assert at_init == 0.0  # the adapter starts as the identity
# The default loss is stplug.losses.PlanningLoss: imitation of the target plus the comfort term, weight 1 each.
history = stplug.finetune(model, examples(512, seed=2), epochs=10, batch_size=32, progress=False).history
first, last = history[0], history[-1]
print(
    f"fine-tuning: imitation {first['imitation']:.3f} -> {last['imitation']:.3f}, comfort {first['comfort']:.1f} -> "
    f"{last['comfort']:.1f} (epoch 1 -> {len(history)})"
)
ids = ["ep0", "ep1", "ep2"]  # one stream per batch row, e.g. one per simulated episode
for step in range(2 * PAST_STEPS):  # one call per planning step; the pool keeps each stream's past embeddings
    observation = default_collate(examples(len(ids), seed=100 + step))["inputs"]  # one per stream, random here
    with torch.no_grad(), model.streams(ids):
        model(observation)
model.end_streams(ids)
print(f"closed loop: {2 * PAST_STEPS} steps of {len(ids)} streams, best plans {tuple(model.captured.best().shape)}")
with tempfile.TemporaryDirectory() as tmp, torch.no_grad():
    path, expected = model.save_adapter(f"{tmp}/adapter"), model(batch)
    model.unload()  # one adapter per planner: release it before loading onto the same planner
    difference = max_abs_diff(stplug.load_adapter(planner, path).eval()(batch), expected)
    print(f"saved {sorted(p.name for p in path.iterdir())} to {path}; reloaded: max difference {difference:.3g}")
assert difference == 0.0
