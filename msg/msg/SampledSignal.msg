# A block of uniformly sampled values of one measured signal (a rig sensor, e.g. transmission
# error from two encoders or a bearing force from a load cell).
# header.stamp: time of the first sample (the sensor's clock); 0: unknown (the receiver then
# takes its receive time as the time of the last sample).
std_msgs/Header header
float64 sample_period     # s between consecutive samples
float64[] data            # the samples, in the unit the receiver is configured with (measured_unit)
