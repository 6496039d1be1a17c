"""egoallo_ros.hands."""
