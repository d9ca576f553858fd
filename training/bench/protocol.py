"""The benchmark's fixed numbers, in one place: noise levels, sizes, seeds, thresholds and the
reference tables it is compared with. Units: levels in degrees = millimetres, thresholds as
fractions of the object diameter, image sizes (H, W) in pixels."""

from __future__ import annotations

LEVELS = (3, 5, 10, 20, 30, 40, 50)
QUICK_LEVELS = (5, 30)
QUICK_N = 4
DEFAULT_N = 50
# network: the network's pose as is; polish: depth polish + score selection from the initial
# pose (no network); scflow2: the product default (network, polish, score selection, NN-ICP and
# multi-start rescues); scflow2-no-rescue: the same without the multi-start rescue
DEFAULT_METHODS = ("initial", "network", "polish", "polish+register", "scflow2-no-rescue", "scflow2", "scflow2-2pass", "icp", "gicp",
                   "scflow2+icp")
# rows that run only when asked for (--methods): scflow2 given the ground truth's visible mask (an oracle detector)
EXTRA_METHODS = ("scflow2+mask",)
QUICK_METHODS = ("initial", "scflow2")
ICP_METHODS = ("icp", "gicp", "scflow2+icp")
SWEEP_ITERATIONS = (1, 2, 4, 6, 8)
SWEEP_LEVEL = 30
FULL_SIZE = (480, 640)  # (H, W)
N_MODEL_POINTS = 2000
ADD_THRESHOLD = 0.1  # x diameter
DEGRADED_MARGIN = 0.05  # x diameter: "degraded" = MSSD grew by more than this
MIN_VISIB_FRACT = 0.1  # BOP19 targets: visible fraction >= 0.1
FRAME_SEED_TAG = 999_983  # frame rng = default_rng([seed, FRAME_SEED_TAG, i]); init rng = [seed, L, i]
PAPER_JITTER_TAG = 424_242  # initial-pose rng of --paper-jitter: default_rng([seed, PAPER_JITTER_TAG, i])
N_BOOTSTRAP = 1000
GICP_EPSILON = 1e-3
# The paper's "Impact of pose initialization" table (BOP AR x 100, YCB-V).
PAPER_INIT_AR = {3: 92.7, 5: 83.8, 10: 64.5, 20: 35.0, 30: 17.6, 40: 7.8, 50: 3.5}
PAPER_REFINED_AR = {3: 91.6, 5: 91.5, 10: 91.5, 20: 90.8, 30: 88.6, 40: 83.2, 50: 70.7}
# EVALUATION.md: the same protocol on YCB-V-like synthetic objects gives this initial AR.
PROTOCOL_CHECK_AR = {3: 93.4, 5: 83.6, 10: 64.0, 20: 32.6, 30: 15.0, 40: 5.6, 50: 1.4}
LMO_NAMES = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher"}
LMO_SYMMETRIC = {10: "eggbox", 11: "glue"}  # symmetric in BOP's LM-O models_info (not in this file's)
