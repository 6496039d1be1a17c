"""egoallo_ros.io."""
