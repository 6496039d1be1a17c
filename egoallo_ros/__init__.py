"""egoallo_ros: EgoAllo body estimation from head poses and egocentric images, for ROS 2."""

__version__ = "0.1.0"
