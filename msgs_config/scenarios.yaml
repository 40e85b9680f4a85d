# The paper's two simulated experiments (section 4). Reference y_d = A*sin(w*t) + offset.
scenario_1:
  description: "y_d = 0.05 sin(0.2 pi t), plant starting on the reference (x0 = 0)"
  amplitude_m: 0.05
  frequency_rad_per_s: 0.6283185307179586   # 0.2*pi
  offset_m: 0.0
  activation_delay_s: 0.0
  duration_s: 20.0
  metrics_window_start_s: 0.0      # the paper averages |e| over the whole run
scenario_2:
  description: "y_d = 0.05 sin(0.2 pi t) + 0.02, controller switched on at 0.5 s"
  amplitude_m: 0.05
  frequency_rad_per_s: 0.6283185307179586
  offset_m: 0.02
  activation_delay_s: 0.5
  duration_s: 20.0
  metrics_window_start_s: 0.55     # the paper's 'average tracking error after 0.55 s'
