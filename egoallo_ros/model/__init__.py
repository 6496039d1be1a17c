"""egoallo_ros.model."""
