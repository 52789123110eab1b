cmake_minimum_required(VERSION 3.8)
project(echoloc_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/SensorFrame.msg"
  "msg/Truth.msg"
  "msg/Prediction.msg"
  "msg/WheelCommand.msg"
  "msg/Label.msg"
  "msg/Bodies.msg"
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
