# The nominal geometry estimated from the scan itself (reverse engineering: no CAD).
# SI units (REP 103): metres. Frame: header.frame_id (the measurement frame).
std_msgs/Header header
# "cylinder"
string shape
# The part-frame origin (z = 0): the point on the axis at the lowest axial coordinate of the
# part's surface points, moved down the axis onto the table plane when the part stands on a
# table that was found (clipping the table band also removes the part's lowest points).
geometry_msgs/Point axis_origin
# Unit axis, signed so that its dot product with the frame's +z is >= 0; if perpendicular
# to +z, so that its dot product with +x is > 0; if perpendicular to both, with +y > 0.
geometry_msgs/Vector3 axis_direction
float64 radius
# Extent of the surface points along the axis.
float64 length
# RMS radial residual of the inliers.
float64 rms_residual
# Cylindricity: max minus min radial deviation of the inliers.
float64 form_error
uint32 inlier_count
uint32 point_count
