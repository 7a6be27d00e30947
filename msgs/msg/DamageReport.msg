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
# Acceptance, with a tolerance given to damage_publisher (or detect --tolerance).
# "" when no tolerance was given; else "pass", "fail" or "not inspected" (no part found, or
# the scan incomplete with nothing out of tolerance).
string verdict
# Ids of the ranges beyond the limit that judges them (their zone's, or the part's).
uint32[] out_of_tolerance
# The part's depth limits, metres (material missing, material in excess); 0 without a tolerance.
float64 tolerance_dent
float64 tolerance_bump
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
