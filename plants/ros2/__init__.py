"""A robot on ROS 2 as the body of a fleet robot: ``plant`` (its measurement and commands), over ``node`` (the
small rclpy layer the live ROS 2 parts share), ``conventions`` (what goes on which topic, in which frame and at
which level: plain values, no ROS import) and ``extra`` (the optional extra's check, which says what to install).

``fdi.ros2`` (the bridge, ``/diagnostics``, the rosbag2 export) builds on these from the viewers' layer.
"""
