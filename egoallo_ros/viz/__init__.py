"""Offscreen pictures of estimates: rendered frames, videos, contact sheets and plots.

Nothing here needs a display or ROS: renders are rasterized with OpenCV into numpy arrays, plots
use matplotlib's Agg backend, and bags are read through `egoallo_ros.io.bags` (rosbags) only when
a bag is rendered.
"""
