# Internal: the unwrapped deviation map and per-slice features (slicer_cwt -> classifier).
std_msgs/Header header
string scan_id
PartGeometry part
bool part_found
float64 slice_pitch
uint32 slice_count
uint32 angle_bins
# Radial deviation from the nominal, metres, row-major [slice][angle]; NaN where unseen.
float32[] deviation
# Points per bin before gap filling, row-major [slice][angle].
uint32[] counts
# Per-slice classifier features, row-major [slice][feature].
uint32 feature_count
float32[] features
# Robust per-point scatter about the regularised surface, metres.
float64 noise_sigma
bool complete
string[] warnings
string source
string[] stage_names
float64[] stage_seconds
