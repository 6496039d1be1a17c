"""egoallo_ros.cli."""
