"""egoallo_ros.pipeline."""
