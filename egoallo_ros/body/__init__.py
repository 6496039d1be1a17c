"""egoallo_ros.body."""
