# Internal: the estimated nominal of a cleaned scan (feature_fitter -> slicer_cwt). The points
# themselves reach the slicer once, on /inspection/cleaned_cloud, joined by scan_id: one large
# transfer fewer between the stages.
std_msgs/Header header
string scan_id
PartGeometry part
# False when no cylinder was found: then part is empty and warnings say why.
bool part_found
bool complete
string[] warnings
string source
string[] stage_names
float64[] stage_seconds
