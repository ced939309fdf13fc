<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>elirl_ros</name>
  <version>0.1.0</version>
  <description>Lifelong inverse reinforcement learning (ELIRL, Mendez, Shivkumar and Eaton, NeurIPS 2018) as a ROS 2 node: learns a shared reward basis online from demonstrations of many tasks, publishes each task's reward, answers reward queries and records/replays demonstrations as MCAP bags.</description>
  <maintainer email="maintainers@elirl-ros.org">elirl_ros maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>elirl_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <!-- MCAP bag I/O (elirl_ros.bag): the MCAP container. rosdep key of the pip
       package `mcap` (python3-mcap on distributions that package it). -->
  <exec_depend>python3-mcap</exec_depend>
  <!-- rosbags (pure Python, Apache-2.0): CDR serialization, .msg parsing and
       RIHS01 type hashes of the bag layer (elirl_ros.bag.cdr / schemas). rosdep
       pip key python3-rosbags-pip (ros/rosdistro#37795); if your rosdep sources
       lack it: pip install rosbags. -->
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- PyYAML: the rosbag2 QoS / bag-metadata YAML (elirl_ros.bag.mcap_io),
       parameter files read by the offline learner (python -m elirl_ros.bag learn,
       option config) and the demo. -->
  <exec_depend>python3-yaml</exec_depend>
  <!-- Matplotlib (imported at run time, Agg backend): the demo's reward maps and
       the experiment reports' plots. -->
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- threadpoolctl: one BLAS thread in-process for the learning entry points
       (elirl_ros.blas: the learner node, python -m elirl_ros.bag, the demo). -->
  <exec_depend>python3-threadpoolctl</exec_depend>

  <test_depend>ament_copyright</test_depend>
  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
