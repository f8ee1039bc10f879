"""A robot's body: the unicycle fdi simulates, and a robot on ROS 2 that it measures and commands instead.

``unicycle`` is the model (the Euler step, the saturation of ``[plant]``, the measurement
and the Jacobians), which the plant, the filter and the controller share; ``ros2`` is a body
fdi does not simulate (``[[robots]] plant = "ros2"``), an
:class:`~fdi.agents.robot.ExternalPlant` over rclpy. Both sit with the robots (layer 3),
under the agents that step them; the ROS 2 viewers and the export are ``fdi.ros2``'s.
"""
