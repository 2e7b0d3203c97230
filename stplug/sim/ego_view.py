"""What a planner is shown of its own motion: the ego's acceleration hidden.

In closed loop the ego's acceleration is what the tracker commanded a step ago: when the plan starts faster
than the ego drives, the tracker accelerates to catch up (stplug.sim.ego), a planner that reads its
acceleration sees that catch-up and plans to continue it, and the next plan starts faster still. The logs a
learned planner is trained on never show that loop (their acceleration is the expert's own, smooth). On the
shipped Pluto-like backbone this feedback costs comfort (steps over nuPlan's 2.4 m/s^2 acceleration bound)
and closed-loop score; with the acceleration shown as 0 the loop is cut.

``EgoAccelerationHidden`` shows the planner the ego's acceleration as 0 in every frame of the observation;
the speed, steering and pose are the ego's, and the world, its tracker and its scoring are not changed. It is
a perception model (stplug.sim.perception.Perception): ``perception_at(..., hide_ego_acceleration=True)``
adds it, so the drivers (``--hide-ego-acceleration``) and the fine-tuning logs see the same thing:

    planner = Occluded(backbone.drive(model), EgoAccelerationHidden())
    samples = backbone.samples(occluded_logs(logs, EgoAccelerationHidden()), ...)

An adapter fine-tuned so names VIEW in its STConfig.observation_views (saved in its folder), and every driver
(stplug.recipes.backbone.Backbone.driven, stplug openloop) shows it its observations so whatever its options say.

A backbone whose features do not read the acceleration (the PGP-like one) is shown the same features.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from .observation import Observation

HIDDEN_ACCELERATION = 0.0  # m/s^2: what the planner is shown instead of the ego's acceleration (steady speed)
VIEW = "ego-acceleration-hidden"  # its name in an adapter's STConfig.observation_views: the drivers then show it so


def hides_ego_acceleration(model: object) -> bool:
    """Whether ``model`` (an adapted planner, or any module) was fine-tuned with the ego's acceleration hidden: its
    ``config.observation_views`` names VIEW."""
    return VIEW in getattr(getattr(model, "config", None), "observation_views", ())


@dataclass(frozen=True)
class EgoAccelerationHidden:
    """The ego's acceleration shown as HIDDEN_ACCELERATION in every frame of the planner's observation."""

    def observe(self, obs: Observation) -> Observation:
        """``obs`` with every ego frame's acceleration HIDDEN_ACCELERATION; the rest of it unchanged."""
        return replace(obs, ego=obs.ego.replace(acc=HIDDEN_ACCELERATION))


__all__ = ["EgoAccelerationHidden", "HIDDEN_ACCELERATION", "VIEW", "hides_ego_acceleration"]
