# Internal: the unwrapped deviation map and per-slice features (slicer_cwt -> classifier,
# damage_publisher). Maps are row-major [slice][angle]; slice i spans
# [z_start + i * slice_pitch, z_start + (i + 1) * slice_pitch); angle bin j spans
# [j, j + 1) * 2 pi / angle_bins.
std_msgs/Header header
string scan_id
PartGeometry part
bool part_found
float64 slice_pitch
float64 z_start
uint32 slice_count
uint32 angle_bins
# Radial deviation from the nominal, metres; NaN where the part was not seen.
float32[] deviation
# Robust low-order background of the deviation (axis/radius misfit), metres.
float32[] background
# Points per bin before gap filling.
uint32[] counts
# Per-slice classifier features, row-major [slice][feature].
uint32 feature_count
float32[] features
# Robust per-point scatter about the regularised surface, metres.
float64 noise_sigma
# Robust noise of the bin values themselves, metres.
float64 map_sigma
# Fraction of bins with a finite deviation; fraction of those that were measured.
float64 coverage
float64 observed_fraction
# Resolution the data supports: axial (m) and angular (rad) spacing of measured bins.
float64 effective_pitch
float64 effective_angle_step
uint64 point_count
# The arm's pass-to-pass offsets are out of the map (two or more passes registered).
bool passes_registered
bool complete
string[] warnings
string source
string[] stage_names
float64[] stage_seconds
