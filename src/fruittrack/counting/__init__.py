"""Fruit counting and density maps over multi-pass drives (Lee et al., Sec. 4-6).

Stages, one module each:

- :mod:`.database`: the fruit instance database (FI-DB) in the world frame: k-d tree nearest neighbour within the
  gate d_th, cumulative-moving-average position (Eq. 7), confirmation at N_min observations, and the duplicate
  merge after the drive;
- :mod:`.frustum`: a detection box's 3D position from the map points that project into its central part (input B);
- :mod:`.lidar_io`: the LiDAR path's inputs (point-cloud map, TUM/KITTI poses with timestamps, camera-from-LiDAR
  calibration, MOT/COCO box files, image timestamps);
- :mod:`.density`: the density grid in the map's ground plane and its CSV, GeoJSON and heatmap PNG writers;
- :mod:`.run`: ``run_count``, the ``fruittrack count`` pipeline for input A (RGB-D sequence) and input B (LiDAR).
"""
