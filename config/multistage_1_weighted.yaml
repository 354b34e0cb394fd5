# multistage_1 with its scenarios weighted by 1 / v0^2, a tuning made at h_min 106 m (with
# multistage_1's E >= 1 bound it was the shipped design until 2026-12-19). Kept beside the
# published weights for the campaign's paired comparison (docs/results/campaign/);
# docs/design.md, "Formulation", has the measurements.
extends: multistage_1
name: multistage_1_weighted
# Weights 9 for v0 = 5 m/s and 1 for v0 = 15 m/s (tree order, v0 varying fastest),
# proportional to 1 / v0^2: thrust scales with v0^2, and with equal weights the four
# v0 = 15 scenarios carried 90 % of the objective (234.35 against 258.92 kN on the
# nominal plant, with the per-corner input bound).
weights: [9, 1, 9, 1, 9, 1, 9, 1]
