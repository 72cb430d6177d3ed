cmake_minimum_required(VERSION 3.16)
project(sftb_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(action_msgs REQUIRED)

# Generate the C and Python interfaces only: nothing here uses the C++ ones (rclpy goes
# through rosidl_typesupport_c, which dispatches to the Fast DDS and introspection C type
# supports), and compiling them took half of a fresh clone's set-up.
list(FILTER AMENT_EXTENSIONS_rosidl_generate_idl_interfaces EXCLUDE REGEX
  "^rosidl_(generator|typesupport|typesupport_fastrtps|typesupport_introspection)_cpp:")

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Setpoint.msg"
  "msg/ActuatorCommand.msg"
  "msg/ControllerState.msg"
  "msg/PIGains.msg"
  "msg/PlantParameters.msg"
  "msg/ChirpProfile.msg"
  "msg/TrialResult.msg"
  "msg/OptimizationResult.msg"
  "msg/OptimizationStep.msg"
  "msg/ChainParameters.msg"
  "msg/DisturbanceSignal.msg"
  "msg/DisturbanceProfile.msg"
  "msg/ChannelDisturbanceResult.msg"
  "msg/DisturbanceTrialResult.msg"
  "srv/RunTrial.srv"
  "srv/ResetTwin.srv"
  "srv/SetProfile.srv"
  "srv/RunDisturbanceTrial.srv"
  "action/Optimize.action"
  DEPENDENCIES std_msgs action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
