# Internal: cleaned points of one scan (cleaner -> feature_fitter: an even stride, on
# /inspection/fit_sample; cleaner -> slicer_cwt: the whole scan, on /inspection/cleaned_cloud).
std_msgs/Header header
string scan_id
# The cleaned surface points, frame header.frame_id, fields x y z FLOAT32, metres; on
# /inspection/cleaned_cloud also pass (UINT16, the pass of each point) when the lines had stamps.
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
# The table plane the part stands on (normal . p = offset, normal towards the part), as found
# by the cleaner, and the half-width of the band clipped about it, metres.
bool table_found
geometry_msgs/Vector3 table_normal
float64 table_offset
float64 table_rms
float64 table_band
string[] warnings
string source
string[] stage_names
float64[] stage_seconds
