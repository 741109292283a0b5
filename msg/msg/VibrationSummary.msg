# Summary of the predictions over the last window, with the node's health counters.
# header.stamp: node-clock time at the end of the window.
std_msgs/Header header
float64 window                       # s, simulated time summarised
float64 input_speed                  # rad/s, mean gear 1 speed over the window
float64 input_torque                 # N m, mean input torque over the window
float64 mesh_frequency               # Hz, z1 n1 / 60 at the mean speed
float64 mesh_force_mean              # N
float64 mesh_force_peak_to_peak      # N
float64 dte_rms                      # m, about its mean
float64 separation_fraction          # share of samples with no tooth contact (0..1)
float64 back_contact_fraction        # share of samples in back-side contact (0..1)
float64[] mesh_order_amplitudes      # N, amplitude of mesh orders 1, 2, ... (index 0 = order 1)
float64 real_time_factor             # simulated s per wall s of kernel computation
uint64 overruns                      # blocks finished after their real-time deadline (total)
uint64 rejected_inputs               # input messages rejected (total, all reasons)
uint64 blowups                       # numerical blow-ups detected and recovered (total)
# What a test rig measures, over the window (amplitudes of mesh orders 1, 2, ...):
float64 transmission_error_rms                   # m, angular transmission error about its mean
float64 transmission_error_gear2_rms             # urad, the same as gear 2's angle
float64[] transmission_error_order_amplitudes    # m
float64[] mesh_deflection_order_amplitudes       # m
float64[] bearing_force_x1_order_amplitudes      # N
float64[] bearing_force_y1_order_amplitudes      # N
float64[] bearing_force_x2_order_amplitudes      # N
float64[] bearing_force_y2_order_amplitudes      # N
