# Internal: per-slice damage probability (lstm_classifier -> damage_publisher).
std_msgs/Header header
string scan_id
string detector
float32[] damage_probability
string[] warnings
string[] stage_names
float64[] stage_seconds
