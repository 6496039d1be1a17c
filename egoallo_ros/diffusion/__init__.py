"""egoallo_ros.diffusion."""
