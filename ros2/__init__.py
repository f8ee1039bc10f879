"""ROS 2: the fleet's diagnosis on ``/diagnostics``, its runs as rosbag2, and ROS 2 robots in the fleet.

``conventions`` says what goes on which topic, in which frame and at which level
(plain values, no ROS import); ``health`` turns the diagnoser's events and the
robots' steps into one ``DiagnosticStatus`` per robot; ``topics`` converts each fleet
message into ROS 2 messages; ``rosbag`` writes a recording as a rosbag2 (``fdi export
--rosbag2``, with ``rosbags``, no ROS install needed); ``node`` is the small rclpy
layer the live parts share; ``bridge`` is the service ``fdi up --ros2`` starts;
``plant`` lets a robot process drive a robot on ROS 2 instead of simulating it
(``[[robots]] plant = "ros2"``). docs/ros2.md has the topics.

Everything but the rosbag2 export needs rclpy, the optional extra
``pip install 'fdi-fleet[ros2]'`` (or a sourced ROS 2 install): ``extra.require`` says so.

Layers: ``extra``, ``conventions``, ``node`` and ``plant`` sit with the robots (a robot
process drives its ROS 2 body); the rest with the other viewers (``fdi.foxglove_bridge``).
"""
