# The damage found on one scan, for CAM planners. SI units.
std_msgs/Header header
string scan_id
PartGeometry part
# Slice thickness along the axis, metres.
float64 slice_pitch
uint32 slice_count
DamageRange[] ranges
# False when the scan arrived incomplete (lines lost, aborted): warnings say what was lost.
bool complete
string[] warnings
# --- beyond the minimum of docs/CONTRACT.md, Messages (DamageReport) ---
# Which classifier labelled the slices ("lstm", "threshold").
string detector
# Damage probability of every slice, slice 0 at z = 0.
float32[] slice_damage_probability
# Where the scan came from (a bag path, a live scanner).
string source
# Seconds spent per stage: stage_names[i] took stage_seconds[i].
string[] stage_names
float64[] stage_seconds
