# Start and end markers of one scan, on /aacmm/scan_status (the lines are on /aacmm/scan_lines).
# A scan is the stream of lines between STARTED and COMPLETED (or ABORTED) with the same scan_id.
# This layout is fixed: bags recorded elsewhere carry it, so it must not grow.
uint8 STARTED=0
uint8 COMPLETED=1
uint8 ABORTED=2
std_msgs/Header header
string scan_id
uint8 state
# Lines and points the scanner sent for this scan (set on COMPLETED; 0 on STARTED).
uint32 lines_sent
uint64 points_sent
