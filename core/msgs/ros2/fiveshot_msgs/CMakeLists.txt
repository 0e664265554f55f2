# Generated from the Rust definitions (core/msgs) and checked by its ros2_package test.
cmake_minimum_required(VERSION 3.8)
project(fiveshot_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Target.msg"
  "msg/GripperState.msg"
  "msg/EpisodeEvent.msg"
  "msg/ActionChunk.msg"
  "msg/SkillChoice.msg"
  "msg/Attention.msg"
  "msg/SafetyEvent.msg"
  "msg/RobotStatus.msg"
  DEPENDENCIES geometry_msgs std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
