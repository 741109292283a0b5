# Parameters of the gear_vibration node (ros__parameters layout): the defaults of the twin's
# settings. Each setting's type, unit, range and description are defined once, in
# gear_vibration/twin/settings.py (SETTINGS); docs/parameters.md is their table, and
# `ros2 param describe` shows them. Units in the comments; a name not listed here is refused.
/gear_vibration:
  ros__parameters:
    config_file: ""            # gear pair YAML; empty: the package's config/gear_pair.yaml
    relief: "short"            # relief design of the gear pair config: none | short | long
    input_type: "float64"      # float64 (speed_topic, torque_topic) | joint_state (joint_topic)
    speed_topic: "/rig/speed"
    torque_topic: "/rig/torque"
    joint_topic: "/joint_states"
    joint_index: 0
    speed_unit: "rpm"          # rpm | r/min | rad/s
    max_speed: 6000.0          # r/min; above: rejected
    max_torque: 10000.0        # N m; above: rejected (negative torque is rejected too)
    stale_after: 0.5           # s
    block_rate: 40.0           # Hz: prediction blocks per second
    output_rate: 10000.0       # Hz: samples per second in the published arrays
    summary_rate: 2.0          # Hz
    summary_window: 0.5        # s
    mesh_orders: 5
    max_lag: 0.5               # s behind the clock before the twin skips ahead
    gap: "hold"                # silence longer than max_gap: hold the last inputs | restart at the next ones
    max_gap: 0.5               # s of silence that make a gap
    max_hold: 5.0              # s; silence longer than this ends the segment even under gap hold
    mcap_path: ""              # e.g. results/twin.mcap
    rrd_path: ""               # e.g. results/twin.rrd
    overwrite: false           # true: an existing mcap_path / rrd_path file is replaced; false: refused
    rerun_connect: ""          # e.g. rerun+http://127.0.0.1:9876/proxy
    foxglove_port: 0           # e.g. 8765: live Foxglove WebSocket server on 127.0.0.1; 0: none
    rerun_full_rate_span: 0.05 # s of each second with every sample in the Rerun recording (docs/rerun.md)
    inject_blowup_after: 0.0   # s; fault injection for tests, 0 = never
    # Measured vibration signal, compared with the twin in mesh orders (docs/residuals.md).
    measured_topic: ""         # empty: no measured signal, no residuals
    measured_type: "gear_vibration_msgs/msg/SampledSignal"  # pkg/msg/Type, e.g. std_msgs/msg/Float64MultiArray
    measured_field: "data"     # number (one sample per message) or array (a block of samples)
    measured_period_field: "sample_period"  # field of the sample period, s; empty: measured_sample_period
    measured_sample_period: 0.0  # s, for arrays without a period field
    measured_output: "dte"     # mesh_force | dte | mesh_stiffness | transmission_error | bearing_force_x1 ... (twin/residual.py)
    measured_unit: "m"         # unit after the gain, any of the output's: N, kN (force); m, mm, um (DTE); N/m
    measured_gain: 1.0         # raw value * gain = value in measured_unit
    residual_sidebands: 17     # gear 1 shaft-order sidebands on each side of each mesh order (>= z1/2: every order between)
    residual_warn: 0.045       # relative residual: WARN above (same pair: < 0.015, docs/residuals.md)
    residual_error: 0.36       # relative residual: ERROR above (a tooth 70 % softer; 40 % softer warns)
    residual_alarm: "threshold" # threshold: residual_warn/_error; band: outside the ensemble's band (ensemble >= 2)
    band_warn: 0.2             # band exceedance (rms over the orders, in band widths): WARN above; truths drawn alike < 0.15
    band_error: 2.0            # band exceedance: ERROR above (root crack of gear 1: 25 % 0.7-1.0, 50 % 3, docs/residuals.md)
    residual_clear: 0.8        # a level clears below 0.8 x its threshold ...
    residual_raise_after: 2    # windows in a row above a threshold raise it
    residual_clear_after: 2    # ... for this many windows in a row
    # ensemble twin: 1 = the nominal twin alone; N > 1 members drawn from the gear pair config's
    # uncertainty: section (a calibration writes it), with 5/50/95 % bands on their own topics
    ensemble: 1
    ensemble_seed: 0
