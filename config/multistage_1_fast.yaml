# multistage_1 on the fast path: every sample gets real-time SQP iterations on the
# scenario tree (HPIPM), while the full IPOPT solve of multistage_1 (soft height
# constraint, retries) runs in a background thread for the state 4 samples (1.2 s)
# ahead and is merged into the plan at that sample. In lock-step runs the merge waits
# for that solve, so the closed loop is reproducible; in real time nothing waits.
# A step whose 2 iterations end outside the tolerances while still moving gets up to
# 2 more (lock-step, 150 samples: 2 instead of 15 steps left for IPOPT to re-solve).
extends: multistage_1
name: multistage_1_fast
solver:
  backend: fast
  fast: {prepare_solver: ipopt_background, background_lead: 4, prepare_iter: 0, max_iter: 2,
       rescue_iter: 2}
