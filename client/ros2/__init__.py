"""occdiff on a live ROS 2 robot through rmw_zenoh's wire conventions, with no ROS installed.

Layers (no import runs upward)::

    keys, attachment, octree    pure: rmw_zenoh's names, the sample attachment, OctoMap's stream
    messages                    CDR through rosbags' typestores (+ octomap_msgs/msg/Octomap)
    tf                          the live transform buffer
    graph                       the Zenoh edge: session, liveliness tokens, subscriptions, publishers
    node                        the loop: queues, transforms, the robot loop, publishing
    cli                         ``occdiff ros``

Zenoh is imported only by :mod:`~occdiff.client.ros2.graph` (when a graph is opened).
"""
