"""Motion-aware past slots: each past planning frame conditioned on how the ego moved since.

A past slot replayed or kept by the pool is the backbone's planning embedding as it was computed
then, in the ego frame of its own time (``STConfig.past_view`` "own"). Where the ego turns, a plan
made 1 s earlier points where the ego was heading then, and nothing in the embeddings says by how
much the frame has turned since. With ``STConfig(slot_motion=True)`` every past slot s is
modulated by its motion m_s, the pose of the ego at that slot seen from the present ego frame, as
StreamPETR's motion-aware layer normalisation conditions its propagated queries on the ego's motion
(Wang et al., ICCV 2023):

    slot_s' = slot_s * (1 + gamma(m_s)) + beta(m_s)      (gamma, beta) = MLP(m_s), its last layer zero at init

    m_s = (dx / MOTION_SCALE_M, dy / MOTION_SCALE_M, sin(dtheta), 1 - cos(dtheta))

(dx, dy, dtheta) being the slot's ego pose in the present ego frame. m_s is zero where the ego has
not moved, and the modulation is the identity at initialisation, so a freshly attached adapter is
still exactly the backbone. Slot 0 (the present) is never modulated. The poses come from the tap's
``ego_pose`` site, (b, 3) [x (m), y (m), heading (rad)] in any frame that stays fixed for a stream
(the world's).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

POSE_CHANNELS = 3  # x (m), y (m), heading (rad), in a frame fixed for the stream
MOTION_CHANNELS = 4  # dx, dy (scaled), sin(dtheta), 1 - cos(dtheta)
MOTION_SCALE_M = 10.0  # m: displacements are divided by this (about 1 s of driving at 10 m/s)


def relative_motion(now: Tensor, past: Tensor) -> Tensor:
    """The motion features of each slot: now (b, 3) and past (b, S, 3) poses -> (b, S, 4).

    Each past pose is expressed in the present ego frame (x forward, y left), then scaled; a slot
    whose pose equals the present's gives zeros."""
    if (
        now.dim() != 2
        or now.shape[-1] != POSE_CHANNELS
        or past.dim() != 3
        or past.shape[-1] != POSE_CHANNELS
        or past.shape[0] != now.shape[0]
    ):
        raise ValueError(
            f"relative_motion expects now (b, {POSE_CHANNELS}) and past (b, S, {POSE_CHANNELS}), "
            f"got {tuple(now.shape)} and {tuple(past.shape)}"
        )
    heading = now[:, None, 2]
    cos, sin = heading.cos(), heading.sin()
    delta = past[..., :2] - now[:, None, :2]  # (b, S, 2) in the stream's frame
    dx = cos * delta[..., 0] + sin * delta[..., 1]
    dy = -sin * delta[..., 0] + cos * delta[..., 1]
    turn = past[..., 2] - heading
    return torch.stack([dx / MOTION_SCALE_M, dy / MOTION_SCALE_M, turn.sin(), 1.0 - turn.cos()], dim=-1)


class MotionModulation(nn.Module):
    """slots (b, S, *A, d) and motion (b, S, 4) -> slots with every past slot scaled and shifted by its motion."""

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.d_model = d_model
        self.mlp = nn.Sequential(nn.Linear(MOTION_CHANNELS, d_model), nn.GELU(), nn.Linear(d_model, 2 * d_model))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, slots: Tensor, motion: Tensor) -> Tensor:
        b, s, d = slots.shape[0], slots.shape[1], slots.shape[-1]
        if motion.shape != (b, s, MOTION_CHANNELS):
            raise ValueError(
                f"motion must be (b, S, {MOTION_CHANNELS}) = ({b}, {s}, {MOTION_CHANNELS}) for slots "
                f"{tuple(slots.shape)}, got {tuple(motion.shape)}"
            )
        if s < 2:
            return slots
        gamma, beta = self.mlp(motion[:, 1:].to(slots.dtype)).chunk(2, dim=-1)  # (b, S-1, d) each
        shape = (b, s - 1) + (1,) * (slots.dim() - 3) + (d,)
        past = slots[:, 1:] * (1.0 + gamma.reshape(shape)) + beta.reshape(shape)
        return torch.cat([slots[:, :1], past], dim=1)
