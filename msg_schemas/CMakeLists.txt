cmake_minimum_required(VERSION 3.8)
project(elirl_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TaskDescription.msg"
  "msg/Demonstration.msg"
  "msg/TaskReward.msg"
  "msg/GroupProjection.msg"
  "msg/KnowledgeBase.msg"
  "msg/Rejection.msg"
  "msg/TaskFit.msg"
  "srv/GetTaskReward.srv"
  "srv/ListTasks.srv"
  "action/Reoptimize.action"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
