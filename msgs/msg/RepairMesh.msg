# The closed triangle mesh of the material the repair of one damage range adds (a dent) or
# removes (a bump), between the measured surface and the nominal cylinder. SI units.
# Vertices are in the part frame (RepairMeshes.header.frame_id), metres: z along the axis from
# the part's z = 0 end, x toward angle 0; triangles are wound outward (closed, watertight).
# The range of the DamageReport with the same scan_id and id.
uint32 range_id
# DamageRange.DENT (material to add) or DamageRange.BUMP (material to remove).
uint8 kind
# Volume the mesh encloses, cubic metres (the range's volume within a few per cent: the
# bins' curvature and the chord of an angle bin).
float64 volume
shape_msgs/Mesh mesh
