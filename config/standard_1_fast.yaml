# standard_1 on the fast path: one real-time SQP iteration every sample, from the full
# IPOPT solve of standard_1 for this sample's predicted state, run in a background
# thread during the previous sample (about 0.06 s of a 0.3 s sample) and joined at the
# start of the step (merge_at: step), so the preparation neither polishes nor linearises
# a plan it then drops. kite-bench, unloaded, 60 steps: 2.26 ms per sample (median;
# feedback 1.83 ms), 256.14 kN against IPOPT's 257.08; with the plan merged in the
# preparation (polished there by one iteration) 3.29 ms, 253.10 kN.
extends: standard_1
name: standard_1_fast
solver:
  backend: fast
  fast: {prepare_solver: ipopt_background, background_lead: 1, prepare_iter: 0, max_iter: 1,
         merge_at: step}
