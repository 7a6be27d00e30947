# Internal: one whole cleaned scan (cleaner -> feature_fitter).
std_msgs/Header header
string scan_id
# The cleaned surface points, frame header.frame_id, fields x y z FLOAT32, metres.
sensor_msgs/PointCloud2 cloud
# Bookkeeping so later stages can tell whether the scan is whole.
bool complete
uint32 lines_expected
uint32 lines_received
uint64 points_expected
uint64 points_received
# Points removed, by reason: removed_reasons[i] removed removed_counts[i] points.
string[] removed_reasons
uint64[] removed_counts
string[] warnings
string source
string[] stage_names
float64[] stage_seconds
