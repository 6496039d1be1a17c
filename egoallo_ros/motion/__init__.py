"""egoallo_ros.motion."""
