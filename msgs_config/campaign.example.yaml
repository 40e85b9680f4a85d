# Example robustness campaign (ehs-ros campaign msgs_config/campaign.example.yaml).
# The three 3-SMC laws on scenario 2 (2 s) at two control periods, each on the same 50 seeded plant draws: bulk
# modulus, leakage, mass, valve gain and supply pressure uncertain, the disturbance amplitude
# and the starting position too. Keys: see ehs_ros/campaign/spec.py.
name: example
seed: 2026
laws: [levant, quasi_continuous, optimal_reaching]
scenario: 2
tau_s: [1e-5, 5e-5]
derivative_source: ideal
duration_s: 2.0
tolerance_m: 1e-3
monte_carlo:
  samples: 50
  parameters:
    Be: {distribution: uniform, relative: 0.3}       # 7e8 Pa +- 30 %
    Ct: {distribution: uniform, low: 0.0, high: 4.0e-12}
    m: {distribution: normal, relative_std: 0.1, min: 100.0}
    kt: {distribution: uniform, relative: 0.2}
    Ps: {distribution: uniform, low: 10.0e6, high: 16.0e6}
    d1_amplitude: {distribution: uniform, low: 0.0, high: 60.0}
    y0: {distribution: uniform, low: -0.01, high: 0.01}
criteria:
  converged_within_s: 0.3
  max_error_after_convergence_m: 2.0e-4
  no_end_stop: true
  max_abs_u_V: 100.0
report: {worst: 10, metric: mean_abs_error_m}
