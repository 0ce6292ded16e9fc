"""The source paper's reported figures, as constants for reports to print beside ours.

Wang et al., "An Underwater 6-DoF Position and Orientation Estimation Method for Divers
Based on the VideoPose5CH Model", Sensors 2026, 26(4):1335. Table 2 (VideoPose5CH per
range band and overall), Table 7 (2D-input/lifter ablation, overall), Table 9
(augmentation ablation, overall).

Units follow the keys: ``*_cm`` centimetres, ``*_deg`` degrees; ``rte`` and ``add_0_5``
are fractions (0.0504 = 5.04 %). Range bands are the true camera-to-diver range ‖t‖ in m.
"""

from __future__ import annotations

from typing import Final

# The range bands of the paper's test sequences live with the scenarios that use them;
# re-exported here beside the tables they index.
from diverfollow.config import RANGE_BANDS_M as RANGE_BANDS_M

#: The keys of one Table-2 row, in the paper's column order.
TABLE2_KEYS: Final[tuple[str, ...]] = (
    "x_err_cm",
    "y_err_cm",
    "z_err_cm",
    "roll_err_deg",
    "pitch_err_deg",
    "yaw_err_deg",
    "trans_err_cm",
    "rte",
    "orient_err_deg",
    "add_0_5",
)

#: Table 2: VideoPose5CH pose errors per range band and overall (means over frames).
TABLE2_VIDEOPOSE5CH: Final[dict[str, dict[str, float]]] = {
    "close": {"x_err_cm": 2.43, "y_err_cm": 2.62, "z_err_cm": 12.77, "roll_err_deg": 7.32, "pitch_err_deg": 6.14,
              "yaw_err_deg": 2.14, "trans_err_cm": 13.84, "rte": 0.0446, "orient_err_deg": 10.84, "add_0_5": 0.9923},
    "medium": {"x_err_cm": 6.61, "y_err_cm": 2.89, "z_err_cm": 29.85, "roll_err_deg": 8.13, "pitch_err_deg": 9.37,
               "yaw_err_deg": 3.03, "trans_err_cm": 31.48, "rte": 0.0633, "orient_err_deg": 14.44, "add_0_5": 0.9698},
    "long": {"x_err_cm": 14.47, "y_err_cm": 7.10, "z_err_cm": 43.01, "roll_err_deg": 5.27, "pitch_err_deg": 10.53,
             "yaw_err_deg": 2.82, "trans_err_cm": 47.37, "rte": 0.0441, "orient_err_deg": 12.86, "add_0_5": 0.8092},
    "overall": {"x_err_cm": 7.33, "y_err_cm": 4.04, "z_err_cm": 27.15, "roll_err_deg": 6.96, "pitch_err_deg": 8.47,
                "yaw_err_deg": 2.62, "trans_err_cm": 29.38, "rte": 0.0504, "orient_err_deg": 12.58, "add_0_5": 0.9307},
}

#: Table 7: detector 2D + VideoPose3D versus refined 2D + VideoPose5CH (overall; no ADD(0.5) reported).
TABLE7_ABLATION_OVERALL: Final[dict[str, dict[str, float]]] = {
    "detector2d_videopose3d": {"x_err_cm": 11.55, "y_err_cm": 7.24, "z_err_cm": 64.95, "roll_err_deg": 11.27,
                               "pitch_err_deg": 12.33, "yaw_err_deg": 10.63, "trans_err_cm": 67.49, "rte": 0.1638,
                               "orient_err_deg": 24.75},
    "refined2d_videopose5ch": {"x_err_cm": 7.33, "y_err_cm": 4.04, "z_err_cm": 27.15, "roll_err_deg": 6.96,
                               "pitch_err_deg": 8.47, "yaw_err_deg": 2.62, "trans_err_cm": 29.38, "rte": 0.0504,
                               "orient_err_deg": 12.58},
}

#: Table 9: training-data augmentation ablation (overall).
TABLE9_AUGMENTATION_OVERALL: Final[dict[str, dict[str, float]]] = {
    "none": {"trans_err_cm": 60.14, "rte": 0.0795, "orient_err_deg": 26.13, "add_0_5": 0.7788},
    "depth": {"trans_err_cm": 39.77, "rte": 0.0628, "orient_err_deg": 19.38, "add_0_5": 0.8371},
    "depth_angle": {"trans_err_cm": 29.38, "rte": 0.0504, "orient_err_deg": 12.58, "add_0_5": 0.9307},
}

#: Reported speed of the full pipeline.
PAPER_FPS: Final[float] = 18.2
PAPER_HARDWARE: Final[str] = "NVIDIA GeForce RTX 3060 laptop (6 GB), AMD Ryzen 7 5800H, 16 GB RAM"
