# Robust multi-stage NMPC: the 8 corner scenarios, robust horizon 1, N = 60 (SPEC section 3).
name: multistage_2
horizon: 60
Ts: 0.3
collocation: {scheme: radau, degree: 3, elements: 1}
cost_sample: start
# h_min 100 m, the plant's own (no back-off). The scenarios hold v0 constant over the
# horizon and the true wind is not, so a back-off was tried: with 6 m (h_min 106) the nine
# study runs of multistage_1 (runs/table4_v4, lock-step over ROS) held 105.96 to 107.39 m,
# the E0 = 3 runs within 4 to 54 mm of 106 m, the E0 >= 5 runs about 1 m above it. The
# back-off cost the whole average-row margin: standard_1 with h_min 106 instead of 100
# flies 454.95 instead of 460.86 kN over the five cases where no design goes infeasible
# (ROS-free lock-step loops, the same plant), and multistage_1 with 6 m flew 454.44.
# Without it (runs/table4_v5) multistage_1 flew 460.75 kN there, its lowest point in the
# nine runs 99.98 m (E0 = 3, c_tilde = 0.04: 0.6 s below h_min, 6 infeasible steps).
# (Earlier designs did need one: before the common input bound below and the 9 : 1
# weights, multistage_1 with 3 m flew down to 94.63 m on E0 = 5, c_tilde = 0.04, and
# without a back-off to 94 m on E0 = 3, c_tilde = 0.028.)
model: {E0: 5.0, c_tilde: 0.028, v0: 10.0, h_min: 100.0}
uncertainty:
  E0: [3.0, 7.0]
  c_tilde: [0.005, 0.04]
  v0: [5.0, 15.0]
robust_horizon: 1
# E = E0 - c_tilde u^2 >= 1 in every scenario: every input of every scenario within the
# smallest sqrt((E0 - 1) / c_tilde) of the tree, 7.07 (the E0 = 3, c_tilde = 0.04 corner).
# At u = 10 that corner has E = -1, where the model flies the kite backwards and upwards;
# plans leaned on it while the true kite, at E0 = 5, c_tilde = 0.04 (E = 1) or E0 = 3,
# c_tilde = 0.028 (E = 0.2), neither turned nor climbed: multistage_1 with u = -10 for 25
# samples down to 95.97 m on (5, 0.04), multistage_2 with u = 10 for 24 samples down to
# 89.83 m on (3, 0.028). The fastest turn of a true kite is at u = sqrt(E0 / (3 c)), 6.45
# and 5.98 there. The bound is on every input, not only on that corner's: each later
# input of a plan is some step's shared first input in the closed loop, held to 7.07.
# (Bounding only that corner's inputs, multistage_2 on E0 = 7, c_tilde = 0.005 dived
# with its first input at -7.07 and went down to 98.97 m at t = 103 s.)
min_glide_ratio: 1.0
# Scenario weights 9 for v0 = 5 m/s and 1 for v0 = 15 m/s (in the tree's order, v0
# varying fastest), i.e. proportional to 1 / v0^2: thrust scales with v0^2, so with equal
# weights the four v0 = 15 scenarios carry 90 % of the objective and the shared first
# input is chosen for a kite in 15 m/s. ROS-free lock-step loops of multistage_1 (every
# input within 7.07) against equal weights with the bound on the (3, 0.04) corner's
# inputs only (the design before both changes): E0 = 5, c_tilde = 0.028, 500 samples,
# multistage_1 258.92 kN, min 106.95 m, 0 infeasible (the study's run over ROS), against
# 234.35 kN, 103.36 m, 11 (the study's run, its initial state moved by 1.7e-6 rad); E0 = 7, c_tilde = 0.005, first 404
# samples, 638.26 against 638.81 kN; E0 = 3, c_tilde = 0.04, first 366 samples, 73.79
# against 78.92 kN (-6.5 %), min 105.96 m both, 6 against 12 infeasible steps.
weights: [9, 1, 9, 1, 9, 1, 9, 1]
solver: {backend: ipopt, tol: 1.0e-8, max_iter: 1000, first_max_iter: 3000}
fallback: shifted_plan
# The height constraint is an exact L1 penalty (1 m of violation below h_min costs like
# 100 kN of average thrust): a feasible robust problem has the hard solution; when the true
# plant leaves the tree's reach, the least-violating plan is flown and the step is counted
# infeasible.
height_constraint: soft
soft_height_weight: 1.0
# A step ending under h_min is re-solved from up to 8 other guesses: the robust problem
# is multi-modal and the shifted plan can sit in the wrong basin. (Retrying only above
# 5 m of violation was cheaper but let multistage_1 on E0=3, c=0.005 go from 3 to 71
# infeasible steps and from 100.02 m to 98.36 m minimum height.)
soft_retries: 8
soft_retry_above_m: 0.0
# Where the robust problem has no solution the retries all fail, at 30 to 60 s a step:
# on multistage_1 with E0=3, c=0.028 two stretches of 19 steps in a row took 1771 s of
# the first 2062 s of solving. After a step whose retries all failed, the next 4
# softened steps are not retried; a step that meets h_min ends the stretch.
soft_retry_cooldown: 4
