# Robust multi-stage NMPC: multistage_1 with N = 60 (SPEC section 3).
extends: multistage_1
name: multistage_2
horizon: 60
