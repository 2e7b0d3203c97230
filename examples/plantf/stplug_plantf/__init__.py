"""A PlanTF-like planner (Cheng et al., "Rethinking Imitation-based Planners for Autonomous Driving", ICRA 2024)
for stplug's embedded world, brought to every stplug command through the backbone interface alone.

    features    an observation -> the planner's arrays (ego state, agent histories, lane pieces), ego frame
    model       PlanTFPlanner: one transformer encoder over ego, agent and map tokens; the ego token's
                mode embeddings decode into multimodal trajectories and their scores
    data        expert logs -> training examples (inputs, target, past frames)
    train       phase 1: every weight trained on the logs (PlanTF's losses)
    checkpoint  weight files (safetensors, the config in the metadata)
    planner     the model (alone or wrapped by stplug) as a closed-loop planner of stplug.sim
    glue        the tap and the Backbone record that stplug's commands use (registered by entry point)
"""
