# One region of the part worth scanning again, and the sweep that covers it. SI units.
# reason: "unseen" (surface the scan did not see) or "low_confidence" (a range the report is
# unsure of: range_id; -1 for unseen surface).
string reason
int32 range_id
# The region in the part frame: axial interval (metres from the part-frame origin) and angular
# interval (radians, wrapping through 0 when angle_end < angle_start; 0 to 2*pi all round).
float64 z_start
float64 z_end
float64 angle_start
float64 angle_end
# Unseen area, or the padded box's area of a low-confidence range, square metres.
float64 area
# "along the axis": the scanner looks along -view_direction (the outward surface normal at the
# region's middle angle, measurement frame) moving along sweep_direction (the part's axis),
# from z_start to z_end. "around the axis": a region all round; both vectors zero.
string sweep
geometry_msgs/Vector3 view_direction
geometry_msgs/Vector3 sweep_direction
