"""ROS 2 nodes of redpar_ros: thin adapters between topics and the numerical core.

``trajectory_publisher``, ``controller`` and ``plant_simulator`` (one class
each), what they share (:mod:`redpar_ros.nodes.common`) and ``redpar-bringup``
(:mod:`redpar_ros.nodes.bringup`). See docs/nodes.md.
"""
