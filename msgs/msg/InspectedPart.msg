# Internal: the estimated nominal of a cleaned scan (feature_fitter -> slicer_cwt), found on the
# stride of the scan the cleaner sends on /inspection/fit_sample. The whole cloud reaches only
# the slicer, on /inspection/cleaned_cloud, joined by scan_id; the slicer completes the part's
# extent, counts and residuals over every point (pipeline.seat_stage).
std_msgs/Header header
string scan_id
PartGeometry part
# Robust radial noise of the fit and the inlier threshold (|residual| <= it), metres.
float64 noise
float64 inlier_threshold
# Angle around the axis that the inliers cover, radians.
float64 arc_coverage
# False when no cylinder was found: then part is empty and warnings say why.
bool part_found
bool complete
string[] warnings
string source
string[] stage_names
float64[] stage_seconds
