# QoS overrides for `ros2 bag play --qos-profile-overrides-path` (rosbag2 Jazzy):
# play the demonstrations transient_local, so a learner started with
# `-p demonstrations_durability:=transient_local` receives the ones published
# before discovery matched it (a volatile publisher's are lost then). The tasks
# topic is transient_local in the bags already.
/demonstrations:
  history: keep_last
  depth: 1000
  reliability: reliable
  durability: transient_local
  deadline:
    sec: 9223372036
    nsec: 854775807
  lifespan:
    sec: 9223372036
    nsec: 854775807
  liveliness: automatic
  liveliness_lease_duration:
    sec: 9223372036
    nsec: 854775807
  avoid_ros_namespace_conventions: false
