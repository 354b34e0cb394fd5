# multistage_1 with an adaptive tree: once the estimator (kite-run --estimator on, switched
# on for this design) is consistent and confident, each step plans over the box
# estimate +- max(3 std, 0.25 | 0.002) of E0 and c_tilde, cut to multistage_1's
# [3, 7] x [0.005, 0.04], E0's interval stretched to where its estimated drift rate takes
# it within the 12 s horizon; v0 spans multistage_1's [5, 15] joined with the estimated
# wind +- max(3 std, 2 m/s). It falls back to the prior box whenever the estimate is
# missing, stale, inconsistent or not confident (kite_control/estimation/adaptive.py).
# It solves from the estimator's state, and an adapted step plans for h >= h_min + 1 m:
# with the box shrunk, the plans lose the slack the far corners gave against measurement
# noise, a wind beyond 15 m/s and what the tree leaves out (docs/design.md, adaptive
# tree). To be judged against multistage_1 on the campaign's draws.
extends: multistage_1
name: multistage_1_adaptive
state_source: estimate
adaptation: {kind: box, k_sigma: 3.0, min_half_width: {E0: 0.25, c_tilde: 0.002},
             max_age_samples: 2, wind_margin: 2.0, height_margin: 1.0,
             drift_lookahead_s: 12.0}
