"""The bundled PGP-like planner (lane-graph traversal sampling, Deo et al. 2021), for the CommonRoad protocol.

features    lane graph, target and neighbour histories from a stplug.sim observation
model       encoders, graph attention, the policy, traversal sampling, aggregation, latent decoder, K-means
data        training samples from expert logs (ego future at 0.5 s, ground-truth traversal)
train       phase 1 (minADE_5 + minADE_10 + MR_5 + MR_10 + 0.5 pi_bc)
planner     the model as a stplug.sim planner (the most probable mode that stays on the route)
checkpoint  weight files (safetensors, the config in the metadata)
"""
