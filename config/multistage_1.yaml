# Robust multi-stage NMPC as published (SPEC section 3): the 8 corner scenarios of the
# box below, robust horizon 1, equal weights, with the glide ratio kept in the model's
# range. docs/design.md, "Formulation", has the measurements behind the implementation's
# choices below; multistage_1_weighted is the tuned variant (weights 9 : 1 by v0) that
# the campaign compares with this one.
name: multistage_1
horizon: 40
Ts: 0.3
collocation: {scheme: radau, degree: 3, elements: 1}
cost_sample: start
# The plant's own h_min, no back-off: a 6 m back-off cost multistage_1 6.3 kN of its
# average row (454.44 against 460.75 kN).
model: {E0: 5.0, c_tilde: 0.028, v0: 10.0, h_min: 100.0}
uncertainty:
  E0: [3.0, 7.0]
  c_tilde: [0.005, 0.04]
  v0: [5.0, 15.0]
robust_horizon: 1
# E = E0 - c_tilde u^2 >= 1 in every scenario, one bound for every input: |u| <= 7.07,
# the (3, 0.04) corner's. Not a tuning but the model's range: where E < 0 the model
# flies the kite backwards, so a kite pointing down climbs, and plans leaned on that.
# Without it, in table 4 (2026-12-19, docs/results/table4_unbounded), the published
# multistage_2 flew into the water on (7, 0.005) (-5.96 m at 145.8 s) and went down to
# 33.26 m on (7, 0.028), multistage_1 to 82.34 m on (3, 0.028) with 44 infeasible steps;
# with it (and weights 9 : 1) they kept 100.92, 100.98 and 100.07 m.
min_glide_ratio: 1.0
# IPOPT's adaptive barrier update (in-process loops on the CVODES plant, steps of both
# updates interleaved, 2026-12-19): on kite-bench's plant and wind, 100 steps, 29 instead
# of 56 iterations per step (median), 0.32 instead of 0.60 s, 0 retried steps against 6;
# on (E0, c_tilde) = (3, 0.04) and (7, 0.005), 150 steps each, 0.36 against 0.76 s and
# 0.42 against 0.59 s, 2 against 4 and 5 against 11 retried steps. The time goes to
# IPOPT's linear algebra: function and derivative evaluations are 15 % of it.
solver: {backend: ipopt, tol: 1.0e-8, max_iter: 1000, first_max_iter: 3000,
         ipopt: {mu_strategy: adaptive}}
fallback: shifted_plan
# An exact L1 penalty (1 m below h_min costs like 100 kN of average thrust): a feasible
# robust problem has the hard solution; where the true plant has left the tree's reach,
# the least-violating plan is flown and the step is counted infeasible.
height_constraint: soft
soft_height_weight: 1.0
# A softened step is re-solved from up to 8 other guesses: the robust problem is
# multi-modal and the shifted plan can sit in the wrong basin (retrying only above 5 m
# let E0 = 3, c_tilde = 0.005 go from 3 to 71 infeasible steps).
soft_retries: 8
soft_retry_above_m: 0.0
# Where no plan is robust the retries all fail, at 30 to 60 s a step; after such a step
# the next 4 softened steps are not retried (a step that meets h_min ends the stretch, a
# step more than twice as far below h_min as the retries ended, plus 1 m, is retried).
soft_retry_cooldown: 4
