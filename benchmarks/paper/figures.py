"""The figures the results are compared with: ``PAPER``, copied from the Tables I-VI of Lobefaro et al. 2025 (measured
on the authors' real glasshouse data, different from ours), and ``ANCHORS``, the authors' code run on this kind of
simulated data on this kind of machine."""

PAPER = {
    "table1": {  # Acc [%], F1 [%] of fruit matching on the 3D maps
        "easy": {"pairs": ["June20-row3/June22-row3", "June20-row3/July07-row3", "June22-row3/July07-row3"],
                 "Ours": [(71.43, 60.00), (70.0, 66.67), (69.23, 66.67)],
                 "Riccardi [23]": [(66.67, 60.00), (33.33, 40.0), (25.0, 0.0)],
                 "Fusaro [6]": [None, (83.0, 0.0), (85.0, 0.0)]},
        "hard": {"pairs": ["June20-row4/June22-row4"], "Ours": [(38.89, 21.43)], "Riccardi [23]": [(37.04, 10.53)],
                 "Fusaro [6]": [None]},
    },
    "table2": {"CPU+GPU": {"hz": 19, "ms": 55, "hz_range": (17, 20), "ms_range": (51, 61)},
               "CPU only": {"hz": 10, "ms": 110, "hz_range": (9, 10), "ms_range": (105, 116)}},
    "table3": {  # association recall [%] per sequence (5 sequences), and detection precision / recall of YOLO
        "sequences": ["June20-row3", "June20-row4", "June22-row3", "June22-row4", "July07-row3"],
        "centers2d": [87.85, 83.31, 84.31, 83.65, 89.17],
        "iou": [87.78, 84.80, 83.78, 83.20, 89.61],
        "centers3d": [96.57, 92.92, 99.50, 94.54, 95.82],
        "det_precision": [94.21, 92.94, 90.48, 91.39, 84.88],
        "det_recall": [49.85, 46.27, 48.66, 50.39, 56.37],
    },
    "table4": {  # association recall, F1 [%]
        "easy": {"pairs": ["June20-row3/June22-row3", "June20-row3/July07-row3", "June22-row3/July07-row3"],
                 "centers2d": [(44.91, 61.99), (17.20, 29.35), (26.95, 42.45)],
                 "iou": [(51.88, 68.32), (33.53, 50.22), (37.16, 54.19)],
                 "centers3d": [(86.57, 92.80), (69.67, 82.12), (62.91, 77.24)]},
        "hard": {"pairs": ["June20-row4/June22-row4"], "centers2d": [(3.32, 6.43)], "iou": [(5.94, 11.21)],
                 "centers3d": [(15.11, 26.26)]},
    },
    "table5": {"easy": [("June20-row3/June22-row3", 2.95, 2.77), ("June20-row3/July07-row3", 4.44, 2.15),
                        ("June22-row3/July07-row3", 4.88, 3.19)],
               "hard": [("June20-row4/June22-row4", 17.64, 13.47)]},
    "table6": {  # per noise level: (recall, F1) [%]
        "easy": {"June20-row3/June22-row3": [(87.10, 93.11), (32.41, 48.95), (25.77, 40.98)],
                 "June20-row3/July07-row3": [(55.25, 71.18), (33.00, 49.62), (11.79, 21.09)],
                 "June22-row3/July07-row3": [(63.70, 77.82), (24.25, 39.04), (19.63, 32.81)]},
        "hard": {"June20-row4/June22-row4": [(15.83, 27.34), (7.80, 14.48), (5.10, 9.70)]},
    },
}

# The authors' code (PRBonn/semantic-spatio-temporal-mapping, centers3d) run on this kind of simulated data on this
# kind of machine, as given in the project's issue.
ANCHORS = {
    "intra_recall": "97.1-97.4",
    "map_ms": "17 ms (58 Hz)",
    "drift": "0.57-0.61 m over 6 m",
    "inter_recall": {"easy": "10.3 (3 cm)", "hard": "26.3 (17 cm)"},
    "associate_hz": "7.1-7.5 Hz",
}
