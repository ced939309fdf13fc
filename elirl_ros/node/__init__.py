"""
ROS 2 node layer of elirl_ros (rclpy); the only layer that imports ROS modules.

Executables (console scripts installed to ``lib/elirl_ros/`` so that
``ros2 run elirl_ros <name>`` finds them): ``learner`` (:mod:`elirl_ros.node.learner`),
``fitter`` (:mod:`elirl_ros.node.fitter`), ``record`` and ``replay``. The nodes share
:mod:`elirl_ros.node.params` (their parameters, from the one table in
:mod:`elirl_ros.engine.parameters`), :mod:`elirl_ros.node.diagnostics`
(``/diagnostics``) and :mod:`elirl_ros.node.qos` (topics, services, QoS); the
learner's publications are in :mod:`elirl_ros.node.publishing`.
"""
