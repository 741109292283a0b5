# Measured vs predicted vibration over one summary window, in orders of the mesh.
# Both signals are order-tracked the same way: put on gear 1's rotation angle (integrated
# from the measured speed) and projected on whole revolutions, so that run-ups compare.
# header.stamp: node-clock time at the end of the window (the summary's stamp).
std_msgs/Header header
string output                      # twin output compared: mesh_force, dte, ...
string unit                        # SI unit of the amplitudes below: N, m, ...
bool valid                         # false: too few revolutions or samples in the window (no residual)
float64 window                     # s, clock time analysed (whole revolutions of gear 1)
float64 revolutions                # gear 1 revolutions analysed (a whole number)
float64 speed                      # rad/s, mean gear 1 speed over the analysed span
uint32 measured_samples            # measured samples in the analysed span
float64[] orders                   # mesh orders: 1, 2, ... and sidebands k +- s/z1 (gear 1 shaft orders)
float64[] measured_amplitude       # unit above, per order
float64[] predicted_amplitude      # unit above, per order
float64[] measured_phase           # rad, per order, against gear 1's tracked angle
float64[] predicted_phase          # rad, per order
float64[] amplitude_ratio          # measured / predicted amplitude, per order
float64[] coherence                # 0..1, per order: magnitude-squared coherence over the revolutions
float64 residual                   # relative rms over the orders: |A_meas - A_pred| / |A_pred|
float64 mesh_residual              # the same sum over the mesh orders only (same denominator)
float64 sideband_residual          # the same sum over the sidebands only; residual^2 = mesh^2 + sideband^2
float64 coherence_mean             # power-weighted mean coherence over the orders (0..1)
uint8 level                        # after hysteresis: 0 OK, 1 WARN (residual_warn), 2 ERROR (residual_error)
