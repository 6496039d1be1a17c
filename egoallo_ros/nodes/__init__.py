"""egoallo_ros.nodes."""
