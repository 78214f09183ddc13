"""Sparse probe data taken from a reference field as an experiment would (SPEC section 3).

Every probe point is a cell centre of the reference grid: a requested height maps to
the nearest row of cell centres, never to an interpolated value.
"""

from __future__ import annotations

#: Supervised sampling heights (m), SPEC section 3. heights8 is the paper's case;
#: the 6 and 4 sets are this project's fixed choice.
HEIGHTS = {
    "heights8": (0.00675, 0.03825, 0.08175, 0.11325, 0.20925, 0.42225, 0.63375, 0.82725),
    "heights6": (0.00675, 0.08175, 0.11325, 0.20925, 0.42225, 0.82725),
    "heights4": (0.00675, 0.11325, 0.42225, 0.82725),
    "heights2": (0.00675, 0.82725),
}
#: Random strategy: this many distinct cell centres, half at z <= RANDOM_SPLIT_Z.
RANDOM_POINTS = 640
RANDOM_SPLIT_Z = 0.15
#: Heights never supervised, where the reconstruction is analysed (m).
ANALYSIS_HEIGHTS = (0.37425, 0.48825, 0.68475, 0.74925)
