# Diagnosis only: multistage_1_fast with an IPOPT plan for every sample (lead 1), in
# lock-step, where the merge waits for the solve (in real time the solve does not fit
# in one sample).
extends: multistage_1_fast
name: multistage_1_fast_lead1
solver:
  fast: {background_lead: 1}
