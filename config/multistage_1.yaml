# Robust multi-stage NMPC: the 8 corner scenarios, robust horizon 1 (SPEC section 3).
# README, "Formulation", has the measurements behind each choice below.
name: multistage_1
horizon: 40
Ts: 0.3
collocation: {scheme: radau, degree: 3, elements: 1}
cost_sample: start
# The plant's own h_min, no back-off: a 6 m back-off cost multistage_1 6.3 kN of its
# average row (454.44 against 460.75 kN) and was not needed with the two choices below.
model: {E0: 5.0, c_tilde: 0.028, v0: 10.0, h_min: 100.0}
uncertainty:
  E0: [3.0, 7.0]
  c_tilde: [0.005, 0.04]
  v0: [5.0, 15.0]
robust_horizon: 1
# E = E0 - c_tilde u^2 >= 1 in every scenario, one bound for every input: |u| <= 7.07,
# the (3, 0.04) corner's. Where E < 0 the model flies the kite backwards, so a kite
# pointing down climbs; plans leaned on that and the true kites between the corners
# went down to 89.83 m.
min_glide_ratio: 1.0
# Weights 9 for v0 = 5 m/s and 1 for v0 = 15 m/s (tree order, v0 varying fastest),
# proportional to 1 / v0^2: thrust scales with v0^2, and with equal weights the four
# v0 = 15 scenarios carried 90 % of the objective (234.35 against 258.92 kN on the
# nominal plant). Weighting c_tilde 12 : 23 as well moved thrust between the plants
# (+7.4 % on the nominal one, -1.7 % on (5, 0.005)) and left the average row at 460.54.
weights: [9, 1, 9, 1, 9, 1, 9, 1]
solver: {backend: ipopt, tol: 1.0e-8, max_iter: 1000, first_max_iter: 3000}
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
# the next 4 softened steps are not retried (a step that meets h_min ends the stretch).
soft_retry_cooldown: 4
