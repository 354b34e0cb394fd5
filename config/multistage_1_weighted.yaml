# multistage_1 with two tuned choices (made at h_min 106 m, both at once): the shipped
# design until 2026-12-19. Kept beside the published design for the campaign's paired
# comparison (docs/results/campaign/); docs/design.md, "Formulation", has the measurements.
extends: multistage_1
name: multistage_1_weighted
# E = E0 - c_tilde u^2 >= 1 in every scenario, one bound for every input: |u| <= 7.07,
# the (3, 0.04) corner's. Where E < 0 the model flies the kite backwards, so a kite
# pointing down climbs; plans leaned on that and the true kites between the corners
# went down to 89.83 m.
min_glide_ratio: 1.0
# Weights 9 for v0 = 5 m/s and 1 for v0 = 15 m/s (tree order, v0 varying fastest),
# proportional to 1 / v0^2: thrust scales with v0^2, and with equal weights the four
# v0 = 15 scenarios carried 90 % of the objective (234.35 against 258.92 kN on the
# nominal plant, with the per-corner input bound).
weights: [9, 1, 9, 1, 9, 1, 9, 1]
