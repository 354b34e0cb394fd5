# standard_1 on the fast path: real-time SQP iterations every sample, the full IPOPT
# solve of standard_1 in a background thread for the next sample's predicted state
# (about 0.1 s of a 0.3 s sample), merged into the plan at that sample.
extends: standard_1
name: standard_1_fast
solver:
  backend: fast
  fast: {prepare_solver: ipopt_background, background_lead: 1, prepare_iter: 0, max_iter: 2}
