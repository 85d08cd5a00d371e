"""Colour video only: fruit tracks and 3D fruit positions from a monocular camera and a box detector (the
CoTracker fruit-tracking paper: multi-fruit tracking and 3-D structure recovery via point tracking).

``point_tracker`` (the interface and the Lucas-Kanade tracker), ``sfm`` (two-view initialisation, PnP,
triangulation, bundle adjustment), ``loop`` (the windowed track-query loop), ``mot_io`` (MOTChallenge files, colour
input), ``outputs``, ``scale``, ``pipeline`` (``run_track_video``).
"""
