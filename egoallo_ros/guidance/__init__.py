"""egoallo_ros.guidance."""
