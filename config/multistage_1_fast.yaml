# multistage_1 on the fast path: every sample gets real-time SQP iterations on the
# scenario tree (HPIPM), while the full IPOPT solve of multistage_1 (soft height
# constraint, retries) runs in a background thread for the state 2 samples (0.6 s)
# ahead and is merged into the plan at that sample. In lock-step runs the merge waits
# for that solve, so the closed loop is reproducible; in real time nothing waits, and the
# lead follows the solve times (2 samples on an idle machine with the settings below).
# Lead 2, not 4: with 4 samples of SQP steps between merges, lock-step runs flew into the
# water on E0 = 5 and 7 with c_tilde = 0.005; with 2 they kept 100.74 and 101.05 m.
# 4 SQP iterations per step, not 2: in lock-step (lead 2) with 2 the loop went below
# h_min - 0.5 m on 4 of the campaign's first 4 draws (87.22 m lowest) where multistage_1
# kept 99.61 m; chosen on draws of another seed (7, turbulent; ROS-free, 2026-12-22):
# draw 5 fell to 81.49 m with 2, kept 100.65 m with 4 (527.88 kN over 45 s, multistage_1
# 489.97 kN); draw 9, 75 s: 397.92 / 402.80 kN (min 100.35 / 99.98 m); the nominal
# plant, 60 s: 243.15 / 266.57 kN, fallbacks 12 / 0. In real time iterations 3 and 4
# start only within the rescue budget (min_iter 2): all 4 always, as on a computer 4x
# slower (--compute-slowdown 4, 150 s, one run each, 2026-12-22), cost 13 deadline
# misses and flew 70.78 kN; budgeted, 0 misses and 159.34 kN (2 iterations, 2026-12-19:
# 2 misses, 142.21 kN). A step that ends outside the tolerances while still moving gets
# up to 2 more.
extends: multistage_1
name: multistage_1_fast
# In real time the background solve has to end within its lead: it stops at tol 1e-5
# with its barrier from mu 1e-3 (its plan is polished by SQP afterwards), 0.43 s median
# against 0.74 s with the design's settings (lead 2 against 4; 256.14 against 227.23 kN
# over 150 s on the nominal plant). Lock-step runs keep the design's settings.
# The tree QP in HPIPM's speed_abs mode (no residuals computed; it stops on the duality
# measure, here 1e-10): each QP of a 40-step loop on E0 = 7, c_tilde = 0.005, solved both
# ways side by side, took 15 instead of 17 iterations and 0.71 x the time, its first
# input within 1.8e-7 (median, 1.3e-4 max, scaled input) of the speed mode's at 1e-8.
# Whole steps side by side: 0.81 x the speed mode's median. kite-bench, unloaded, 40
# steps: 17.9 and 16.3 ms (median, two runs, 2 iterations per step then; 24.3 ms in
# the speed mode, two days before);
# over the study's nine plants (lock-step over ROS) within -2.43 to +7.04 % of the IPOPT
# design's thrust (speed mode: -2.47 to +5.35 %).
solver:
  backend: fast
  fast: {prepare_solver: ipopt_background, background_lead: 2, prepare_iter: 0, max_iter: 4,
       min_iter: 2,
       rescue_iter: 2, realtime_ipopt: {tol: 1.0e-5, mu_init: 1.0e-3},
       qp: {mode: speed_abs, tol_comp: 1.0e-10}}
