# Nominal economic NMPC with the model E0 = 3, c_tilde = 0.005 (SPEC section 3, standard_2).
name: standard_2
horizon: 40
Ts: 0.3
collocation: {scheme: radau, degree: 3, elements: 1}
cost_sample: start
model: {E0: 3.0, c_tilde: 0.005, v0: 10.0}
solver: {backend: ipopt, tol: 1.0e-8, max_iter: 1000, first_max_iter: 3000}
fallback: shifted_plan
