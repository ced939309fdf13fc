"""
ROS 2 node layer of elirl_ros (rclpy); the only layer that imports ROS modules.

Executables (console scripts installed to ``lib/elirl_ros/`` so that
``ros2 run elirl_ros <name>`` finds them): ``learner`` (:mod:`elirl_ros.node.learner`),
``record`` and ``replay``.
"""
