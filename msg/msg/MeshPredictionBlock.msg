# A block of gear mesh predictions, sampled uniformly at sample_period.
# header.stamp: node-clock time of the first sample; header.frame_id: "<gear pair>/<relief>".
std_msgs/Header header
float64 sample_period        # s, between consecutive samples
float64 input_speed          # rad/s, gear 1 (input) speed at the end of the block
float64 input_torque         # N m, input torque T1 at the end of the block
float64[] mesh_force         # N, mesh force F_m; < 0 back-side contact, 0 tooth separation
float64[] dte                # m, dynamic transmission error along the line of action, from the middle of
                             #   the backlash gap: drive flanks touch when it exceeds the dynamic backlash
                             #   (0.2 mm nominal), back flanks below minus it
float64[] mesh_stiffness     # N/m, effective mesh stiffness (load sharing between pairs)
int8[] contact_state         # 0 no contact, or flanks parting (a flank only pushes); +1..+5 drive-side case of
                             #   docs/model.md §4; -1..-5 back side
# What a test rig measures (docs/model.md §5.1):
float64[] mesh_deflection    # m, elastic mesh deflection f(b~, Delta) along the line of action; 0 in the gap
float64[] transmission_error # m, angular transmission error rb1 thz1 + rb2 thz2 along the line of action,
                             #   as a pair of shaft encoders reports it (zero: flanks centred in the gap)
float64[] transmission_error_gear2  # urad, the same as gear 2's angle (transmission_error / rb2)
float64[] bearing_force_x1   # N, force on gear 1's bearing along x (centre line, gear 1 -> gear 2)
float64[] bearing_force_y1   # N, force on gear 1's bearing along y (z cross x, z along gear 1's spin)
float64[] bearing_force_x2   # N, force on gear 2's bearing along x
float64[] bearing_force_y2   # N, force on gear 2's bearing along y
