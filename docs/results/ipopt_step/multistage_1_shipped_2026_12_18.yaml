# multistage_1 as shipped until 2026-12-19 (commit e89e967): the baseline of the IPOPT-step
# measurements in README.md here (weights 9 : 1, min_glide_ratio 1, IPOPT's monotone barrier).
name: multistage_1_shipped_2026_12_18
horizon: 40
Ts: 0.3
collocation: {scheme: radau, degree: 3, elements: 1}
cost_sample: start
model: {E0: 5.0, c_tilde: 0.028, v0: 10.0, h_min: 100.0}
uncertainty:
  E0: [3.0, 7.0]
  c_tilde: [0.005, 0.04]
  v0: [5.0, 15.0]
robust_horizon: 1
min_glide_ratio: 1.0
weights: [9, 1, 9, 1, 9, 1, 9, 1]
solver: {backend: ipopt, tol: 1.0e-8, max_iter: 1000, first_max_iter: 3000}
fallback: shifted_plan
height_constraint: soft
soft_height_weight: 1.0
soft_retries: 8
soft_retry_above_m: 0.0
soft_retry_cooldown: 4
