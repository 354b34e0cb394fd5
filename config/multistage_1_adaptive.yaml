# multistage_1 with an adaptive tree: once the estimator (kite-run --estimator on, switched
# on for this design) is consistent and confident, each step plans over the box
# estimate +- max(3 std, 0.25 | 0.002) of E0 and c_tilde, cut to multistage_1's
# [3, 7] x [0.005, 0.04]; v0 keeps [5, 15]. It falls back to that prior box whenever
# the estimate is missing, stale, inconsistent or not confident
# (kite_control/estimation/adaptive.py). To be judged against multistage_1 on the
# campaign's draws.
extends: multistage_1
name: multistage_1_adaptive
adaptation: {kind: box, k_sigma: 3.0, min_half_width: {E0: 0.25, c_tilde: 0.002},
             max_age_samples: 2}
