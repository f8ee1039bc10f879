"""ROS 2: the fleet's diagnosis on ``/diagnostics``, and its runs as rosbag2.

``health`` turns the diagnoser's events and the robots' steps into one ``DiagnosticStatus``
per robot; ``topics`` converts each fleet message into ROS 2 messages; ``rosbag`` writes a
recording as a rosbag2 (``fdi export --rosbag2``, with ``rosbags``, no ROS install needed);
``bridge`` is the service ``fdi up --ros2`` starts. docs/ros2.md has the topics.

What goes on which topic, the rclpy layer and the extra's check are the robots' side
(``fdi.plants.ros2``: ``conventions``, ``node``, ``extra``), beside the body a robot process drives on
ROS 2 (``fdi.plants.ros2.plant``, ``[[robots]] plant = "ros2"``). Everything but the rosbag2 export needs
rclpy, the optional extra ``pip install 'fdi-fleet[ros2]'`` (or a sourced ROS 2 install).

Layer: with the other viewers (``fdi.foxglove_bridge``).
"""
