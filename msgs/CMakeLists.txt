cmake_minimum_required(VERSION 3.8)
project(damage_inspection_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(action_msgs REQUIRED)
find_package(shape_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ScanStatus.msg"
  "msg/PartGeometry.msg"
  "msg/DamageRange.msg"
  "msg/DamageReport.msg"
  "msg/CleanedScan.msg"
  "msg/InspectedPart.msg"
  "msg/SliceProfiles.msg"
  "msg/SliceLabels.msg"
  "msg/RepairMesh.msg"
  "msg/RepairMeshes.msg"
  "msg/RescanRequest.msg"
  "msg/RescanRequests.msg"
  "action/Inspect.action"
  DEPENDENCIES std_msgs geometry_msgs sensor_msgs action_msgs shape_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
