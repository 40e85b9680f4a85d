# Plant parameters of the asymmetric single-rod cylinder, SI units.
# Table 1 of the seed paper (m .. kt) plus what the paper leaves unstated (stroke, initial
# pressures, disturbance shape), each with the reason for the value chosen.
# Unknown keys are refused; see ehs_ros/model.py (PlantParameters) for every key and its unit.
# A plant file names EVERY key below (a missing key, an empty file or a key given twice is
# refused with one line naming it), or it starts with
#     inherit: table1
# and then names only what differs: every key it leaves out takes the value of this table.
m_kg: 320.0                      # moving mass
Ps_Pa: 14.0e6                    # supply pressure
Pr_Pa: 0.0                       # return (tank) pressure
b_Ns_per_m: 2000.0               # viscous damping
A1_m2: 0.0314                    # rodless-chamber piston area
A2_m2: 0.016014                  # rod-chamber annulus area
V01_m3: 0.015                    # rodless-chamber volume at y = 0
V02_m3: 0.008                    # rod-chamber volume at y = 0
beta_e_Pa: 7.0e8                 # effective bulk modulus
Ct_m3_per_s_Pa: 4.0e-13          # internal (cross-piston) leakage coefficient
kt_m3_per_s_V_sqrtPa: 8.91e-8    # valve flow gain kt = kv*kq (printed as k_1 in Table 1)
# Not in the paper:
stroke_min_m: -0.25              # end stops; V01 + A1*y and V02 - A2*y stay > 0 (0.477 m, 0.4996 m)
stroke_max_m: 0.25
load_force_N: 0.0                # external load F_l (eq 1), known to the model-based derivative source
d1_amplitude_m_per_s2: 31.25     # matched disturbance d1 = a*sin(w*t) in the velocity equation (paper)
d1_frequency_rad_per_s: 1.0
d2_amplitude_N_per_s: 0.0        # disturbance d2 of the force-rate equation (eq 6), off as in the paper
d2_frequency_rad_per_s: 0.0
# Initial state. The paper states x0 = (0, 0, 0), i.e. x3 = A1*P1 - A2*P2 = 0, but not the
# pressures. null = the physical choice P1 = Ps*A2/(A1+A2), P2 = Ps*A1/(A1+A2), which gives
# x3 = 0 and P1 + P2 = Ps.
y0_m: 0.0
v0_m_per_s: 0.0
P1_0_Pa: null
P2_0_Pa: null
