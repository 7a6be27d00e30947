# Where a second scan of one part would make its report surer, published with each
# DamageReport (empty when nothing is asked). header.frame_id is the report's frame (the
# measurement frame of view_direction and sweep_direction).
std_msgs/Header header
string scan_id
RescanRequest[] requests
