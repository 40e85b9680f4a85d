# Controller gains, by law name (ehs_ros/laws/). Units: alpha [V]; Km, KM [m/(s^3 V)];
# C [m/s^3]; jerk_scale [m/s^3]; beta1, beta2 dimensionless; pid gains per their names.
# The 3-SMC values are the paper's (section 4): alpha = 100, beta1 = 3, beta2 = 20,
# bounds C = 30000, Km = 1000, KM = 3000, so alpha_r = alpha*Km - C = 70000 m/s^3.
levant:
  alpha: 100.0
  beta1: 3.0
  beta2: 20.0
  jerk_scale: 1.0
quasi_continuous:
  alpha: 100.0
  beta1: 3.0
  beta2: 20.0
  jerk_scale: 1.0
optimal_reaching:
  alpha: 100.0
  Km: 1000.0
  KM: 3000.0
  C: 30000.0
