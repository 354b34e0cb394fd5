# multistage_1 with one linear-algebra setting changed (MUMPS pivot tolerance 1e-4
# instead of IPOPT's default 1e-6): equally converged solves (tol 1e-8), to measure how
# far the closed loop of the reference IPOPT path moves under such a change.
extends: multistage_1
name: multistage_1_pivtol
solver:
  ipopt: {mumps_pivtol: 1.0e-4}
