"""Colour video only: fruit tracks and 3D fruit positions from a monocular camera and a box detector after the paper
"Multi-Fruit Tracking and 3-D Structure Recovery via CoTracker"
(its text names no author or year; cited here by its title, "the CoTracker fruit paper").

``point_tracker`` (the interface and the Lucas-Kanade tracker), ``sfm`` (two-view initialisation, PnP,
triangulation, bundle adjustment), ``loop`` (the windowed track-query loop), ``mot_io`` (MOTChallenge files, colour
input), ``outputs``, ``scale``, ``pipeline`` (``run_track_video``).
"""
