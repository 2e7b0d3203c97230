"""Quick start: attach stplug to a planner, fine-tune the adapter, plan in closed loop.

Run it with ``stplug quickstart`` or ``python -m stplug.quickstart``. The
planner is a small Pluto-shaped toy (stplug.toys); with your own planner only
the Tap changes: it says where the planning embedding, the queries, the scene
tokens and the outputs live.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

import stplug
from stplug.testing import max_abs_diff
from stplug.toys import TINY, TOYS, PlutoShaped, examples, stream_inputs
from stplug.toys.pretrain import pretrain

CLOSED_LOOP_STEPS = 15  # planning steps of the little closed-loop demo (1.5 s at 10 Hz)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="stplug quickstart", description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=256, help="fine-tuning examples (default 256)")
    parser.add_argument("--epochs", type=int, default=5, help="fine-tuning epochs (default 5, as the paper)")
    parser.add_argument("--pretrain-epochs", type=int, default=15, help="phase-1 epochs of the toy backbone")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    torch.manual_seed(args.seed)
    toy = TOYS["pluto"]
    planner = PlutoShaped(TINY)  # stands for your own trained planner: a quick phase 1 first
    losses = pretrain(planner, toy.tap(TINY), examples(toy, TINY, args.examples, seed=args.seed + 9, past_offset=None),
                      epochs=args.pretrain_epochs, seed=args.seed)
    print(f"phase 1 (whole planner, {args.pretrain_epochs} epochs): loss {losses[0]:.2f} -> {losses[-1]:.2f}")

    # The three lines.
    tap = stplug.Tap(
        planning=("decoder", "b r m d"), queries=("decoder@query", "b r m d"),
        scene=("encoder", "b n d"), scene_mask=("decoder@mask", "b n"),
        trajectory=("[trajectory]", "b r m t c"), score=("[score]", "b r m"),
        trajectory_channels="x y cos sin vx vy",
    )
    model = stplug.attach(planner, tap, stplug.STConfig(fusion="sum", interval=10, window=20))
    model.print_trainable_parameters()

    batch = toy.inputs(TINY, 4, seed=args.seed + 1)
    with torch.no_grad():
        print(f"max |wrapped - backbone| at init: {max_abs_diff(model.eval()(batch), planner(batch)):.3g}")

    data = examples(toy, TINY, args.examples, seed=args.seed + 2)  # history by replay of frame -10
    result = stplug.finetune(model, data, epochs=args.epochs, batch_size=32, seed=args.seed)
    for h in result.history:
        print(f"epoch {int(h['epoch'])}: loss {h['loss']:.4f} (imitation {h['imitation']:.4f}, "
              f"comfort {h['comfort']:.4f}) lr {h['lr']:.2e} {h['seconds']:.2f}s")

    # Closed loop: one stream per batch row; the pool remembers each stream's intentions.
    frames = stream_inputs(toy, TINY, 4, steps=CLOSED_LOOP_STEPS, seed=args.seed + 3)
    with torch.no_grad():
        for frame in frames:
            with model.streams(["ep0", "ep1", "ep2", "ep3"]):
                model(frame)
            plan = model.captured.best()  # (b, T, C): the best-scoring candidate per stream
        model.end_streams(["ep0", "ep1", "ep2", "ep3"])
    print(f"closed loop: {CLOSED_LOOP_STEPS} steps of 4 streams, last plan shape {tuple(plan.shape)}")

    with tempfile.TemporaryDirectory() as tmp:
        path = model.save_adapter(Path(tmp) / "adapter")
        with torch.no_grad():
            expected = model.eval()(batch)
        model.unload()  # one adapter per planner at a time: give the planner back before loading onto it
        again = stplug.load_adapter(planner, path).eval()
        with torch.no_grad():
            print(f"saved and reloaded adapter: max difference {max_abs_diff(again(batch), expected):.3g}")


if __name__ == "__main__":
    main()
