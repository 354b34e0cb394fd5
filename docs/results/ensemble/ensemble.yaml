# Ensemble of the table4 average-row cases: the initial theta moved by -0.05 and +0.05 deg
controllers: [multistage_1, standard_1, standard_2, standard_3]
duration: 150
cases:
  - {E0: 5, c_tilde: 0.005, x0_deg: [19.95, 30, 0], id: E0-5_c_tilde-0.005_theta-19.95}
  - {E0: 5, c_tilde: 0.005, x0_deg: [20.05, 30, 0], id: E0-5_c_tilde-0.005_theta-20.05}
  - {E0: 5, c_tilde: 0.028, x0_deg: [19.95, 30, 0], id: E0-5_c_tilde-0.028_theta-19.95}
  - {E0: 5, c_tilde: 0.028, x0_deg: [20.05, 30, 0], id: E0-5_c_tilde-0.028_theta-20.05}
  - {E0: 7, c_tilde: 0.005, x0_deg: [19.95, 30, 0], id: E0-7_c_tilde-0.005_theta-19.95}
  - {E0: 7, c_tilde: 0.005, x0_deg: [20.05, 30, 0], id: E0-7_c_tilde-0.005_theta-20.05}
  - {E0: 7, c_tilde: 0.028, x0_deg: [19.95, 30, 0], id: E0-7_c_tilde-0.028_theta-19.95}
  - {E0: 7, c_tilde: 0.028, x0_deg: [20.05, 30, 0], id: E0-7_c_tilde-0.028_theta-20.05}
  - {E0: 7, c_tilde: 0.04, x0_deg: [19.95, 30, 0], id: E0-7_c_tilde-0.04_theta-19.95}
  - {E0: 7, c_tilde: 0.04, x0_deg: [20.05, 30, 0], id: E0-7_c_tilde-0.04_theta-20.05}
