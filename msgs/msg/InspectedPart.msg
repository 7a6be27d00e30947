# Internal: the cleaned scan with its estimated nominal (feature_fitter -> slicer_cwt).
std_msgs/Header header
string scan_id
PartGeometry part
# False when no cylinder was found: then part is empty and warnings say why.
bool part_found
sensor_msgs/PointCloud2 cloud
bool complete
string[] warnings
string source
string[] stage_names
float64[] stage_seconds
