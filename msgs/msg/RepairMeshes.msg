# The repair geometry of one scan's damage ranges, published with its DamageReport.
# header.frame_id is the part frame (the child frame damage_publisher puts on /tf_static).
std_msgs/Header header
string scan_id
# One mesh per range that has measured bins under it; a range without (reported from the
# classifier's slices alone) has none.
RepairMesh[] meshes
