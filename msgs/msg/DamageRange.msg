# One damaged region of the part surface, in the part frame of PartGeometry. SI units.
uint8 DENT=0  # material missing
uint8 BUMP=1  # material in excess
uint32 id
uint8 kind
# Axial interval, metres from the part-frame origin.
float64 z_start
float64 z_end
# Angular interval, radians, right-handed about the axis from angle 0: angle_start in
# [0, 2*pi), angle_end in [0, 2*pi]. The range wraps through 0 when angle_end < angle_start;
# a range all the way round is angle_start = 0, angle_end = 2*pi.
float64 angle_start
float64 angle_end
# Largest |radial deviation| inside the range, metres.
float64 max_depth
# Mean |radial deviation| over the range, metres.
float64 mean_depth
# Area of the range on the nominal surface, square metres.
float64 area
# Material to add back (DENT) or remove (BUMP), cubic metres.
float64 volume
# First and last slice of the range (inclusive).
uint32 slice_start
uint32 slice_end
# Mean damage probability of the range's slices, in [0, 1].
float32 confidence
