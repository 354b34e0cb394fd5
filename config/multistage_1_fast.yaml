# multistage_1 on the fast path: every sample gets real-time SQP iterations on the
# scenario tree (HPIPM), while the full IPOPT solve of multistage_1 (soft height
# constraint, retries) runs in a background thread for the state 2 samples (0.6 s)
# ahead and is merged into the plan at that sample. In lock-step runs the merge waits
# for that solve, so the closed loop is reproducible; in real time nothing waits, and the
# lead follows the solve times (2 samples on an idle machine with the settings below).
# Lead 2, not 4: with 4 samples of SQP steps between merges, lock-step runs over ROS flew
# into the water on E0 = 5 and 7 with c_tilde = 0.005 (at t = 106.8 and 81.9 s: SQP steps
# turned the kite the other way in a dive, then IPOPT steered it back too late); with
# lead 2 the same runs over ROS kept 100.74 and 101.05 m (344.40 and 624.90 kN, against
# the IPOPT design's 353.09 and 647.65).
# A step whose 2 iterations end outside the tolerances while still moving gets up to
# 2 more (lock-step, 150 samples: 2 instead of 15 steps left for IPOPT to re-solve).
extends: multistage_1
name: multistage_1_fast
# In real time the background solve has to end within its lead, and the SQP iterations
# hold the optimum only a sample or two after a merged plan: it stops at tol 1e-5 with
# its barrier from mu 1e-3 (its plan is polished by SQP afterwards). Over ROS in real time,
# 150 s on the nominal plant: solves 0.43 s median, lead 2 samples, 256.14 kN, minimum
# 100.27 m, against 0.74 s, lead 4, 227.23 kN, 98.90 m with the design's IPOPT settings
# (lock-step IPOPT loop: 258.60 kN). Lock-step runs keep the design's settings.
solver:
  backend: fast
  fast: {prepare_solver: ipopt_background, background_lead: 2, prepare_iter: 0, max_iter: 2,
       rescue_iter: 2, realtime_ipopt: {tol: 1.0e-5, mu_init: 1.0e-3}}
