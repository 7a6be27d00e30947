# Internal: the estimated nominal of a scan (feature_fitter -> slicer_cwt): axis, radius and noise,
# found on the stride of the scan that the cleaner sends on /inspection/fit_sample once the table
# is clipped (before the outlier and duplicate steps). part.axis_origin is a point on the axis
# (not yet the part-frame origin); length and the counts are 0. The cleaned cloud reaches only
# the slicer, on /inspection/cleaned_cloud, joined by scan_id; the slicer completes the fit over
# every cleaned point (pipeline.seat_stage: inliers, extent, origin, the checks).
std_msgs/Header header
string scan_id
PartGeometry part
# Robust radial noise of the fit, metres.
float64 noise
# False when no cylinder was found: then part is empty and warnings say why.
bool part_found
bool complete
string[] warnings
string source
string[] stage_names
float64[] stage_seconds
