# Nominal economic NMPC with the nominal model and horizon 60 (SPEC section 3, standard_3).
name: standard_3
horizon: 60
Ts: 0.3
collocation: {scheme: radau, degree: 3, elements: 1}
cost_sample: start
model: {E0: 5.0, c_tilde: 0.028, v0: 10.0}
solver: {backend: ipopt, tol: 1.0e-8, max_iter: 1000, first_max_iter: 3000}
fallback: shifted_plan
