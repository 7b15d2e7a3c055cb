"""The joint kernel's flat arrays: its parameter slots (one per :class:`~agof_viz.joints.params.JointParams`
field) and its state slots, declared once for the kernel (:mod:`agof_viz.joints.kernel`, whose cache stamp
covers this file: an edit here recompiles it), the tracker and the tests; the lock's status codes."""

from __future__ import annotations

from agof_viz.filters.layout import Layout

GRID_BINS = 120
"""The grid over δ: log-probabilities of this many headings (3° apart)."""

PARAMS = Layout("joint params")
"""The kernel's parameters, one slot per :class:`~agof_viz.joints.params.JointParams` field in its order
(declared with the state's slots in this module, whose source the kernel's cache stamp covers, so it is
rebuilt whenever they change; ``JointParams.pack`` checks that the two agree)."""
P_HEADING_DRIFT = PARAMS.add("heading_drift")
P_MAG_HEADING_DRIFT = PARAMS.add("mag_heading_drift")
P_ACC_NOISE = PARAMS.add("acc_noise")
P_MIN_HORIZONTAL = PARAMS.add("min_horizontal")
P_HIGH_PASS = PARAMS.add("high_pass")
P_CORRELATION = PARAMS.add("correlation")
P_ACQUIRED_SIGMA = PARAMS.add("acquired_sigma")
P_TILT_SIGMA = PARAMS.add("tilt_sigma")
P_REL_DRIFT = PARAMS.add("rel_drift")
P_JOINT_NOISE = PARAMS.add("joint_noise")
P_GATE = PARAMS.add("gate")
P_RIGID_TOL = PARAMS.add("rigid_tol")
P_RIGID_SHARE = PARAMS.add("rigid_share")
P_RIGID_RATE = PARAMS.add("rigid_rate")
P_RIGID_NOISE = PARAMS.add("rigid_noise")
P_RIGID_LAG = PARAMS.add("rigid_lag")
P_AXIS_NOISE = PARAMS.add("axis_noise")
P_AXIS_RATE_NOISE = PARAMS.add("axis_rate_noise")
P_MEASURE_PERIOD = PARAMS.add("measure_period")
P_GRID_PERIOD = PARAMS.add("grid_period")
P_GAP_RATE = PARAMS.add("gap_rate")
P_LOST_AFTER = PARAMS.add("lost_after")
P_OWN_TILT_NOISE = PARAMS.add("own_tilt_noise")
P_OWN_HEADING_NOISE = PARAMS.add("own_heading_noise")
P_NORTH_TRUST = PARAMS.add("north_trust")
P_NORTH_WINDOW = PARAMS.add("north_window")
P_NORTH_CORRELATION = PARAMS.add("north_correlation")
P_NORTH_REJECT = PARAMS.add("north_reject")
P_CONVERGED_SIGMA = PARAMS.add("converged_sigma")
P_OUTLIER = PARAMS.add("outlier")
P_OUTSIDE_VAR = PARAMS.add("outside_var")
P_GRID_FLOOR = PARAMS.add("grid_floor")
P_CONFIRM_RATIO = PARAMS.add("confirm_ratio")
P_CONFIRM_WIDTH = PARAMS.add("confirm_width")
P_CONFIRM_EVIDENCE = PARAMS.add("confirm_evidence")
P_NIS_WINDOW = PARAMS.add("nis_window")
P_NIS_LIMIT = PARAMS.add("nis_limit")
P_NIS_CONFIRM = PARAMS.add("nis_confirm")
P_NIS_CAP = PARAMS.add("nis_cap")
P_JOINT_TILT_RATE = PARAMS.add("joint_tilt_rate")
P_HINGE_FLOOR = PARAMS.add("hinge_floor")

STATE = Layout("joint state")
S_T = STATE.add("t")  # the last sample's time
S_W1 = STATE.add("w1", 3)  # both rates at the last sample (ω̇, prediction)
S_W2 = STATE.add("w2", 3)
S_LP1 = STATE.add("lp1", 2)  # the horizontal joint accelerations' low-pass (for the high-pass)
S_LP2 = STATE.add("lp2", 2)
S_DELTA = STATE.add("delta")  # the grid's δ and variance
S_VAR = STATE.add("var")
S_REL = STATE.add("rel", 4)  # the relative filter: rel and the covariance of its error
S_P = STATE.add("p", 9)
S_HAVE_PREV = STATE.add("have_prev")  # 1: the last sample had both gyros (rel could be predicted)
S_FRESH = STATE.add("fresh")  # 1: the high-pass starts afresh
S_STARTED = STATE.add("started")  # 1: the relative filter holds a lock
S_TM = STATE.add("tm")  # the last measurement's time and rates (ω̇ over the interval)
S_WM1 = STATE.add("wm1", 3)
S_WM2 = STATE.add("wm2", 3)
S_DIFFUSE = STATE.add("diffuse")  # rad² of heading drift not yet spread over the grid
S_NORTH = STATE.add("north")  # the shadow's recent disagreement with the norths (rad²)
S_NORTH_EXCESS = STATE.add("north_excess")  # … beyond the shadow's own heading variance (rad²)
S_STATUS = STATE.add("status")  # SEARCHING, TRACKING, CONVERGED or LOST
S_WHY = STATE.add("why")  # why the last lock was dropped (WHY_*)
S_NIS = STATE.add("nis")  # the recent normalised innovation per degree of freedom …
S_NIS_TIME = STATE.add("nis_time")  # … and the seconds of measurements in it since the lock (or a gap)
S_EVIDENCE = STATE.add("evidence")  # s of heading-informative motion since the lock (or a gap)
S_RATIO = STATE.add("ratio")  # log of how much likelier the grid finds the lock than any other heading
S_LAST = STATE.add("last")  # the last time both sensors had data
S_TG = STATE.add("tg")  # the grid's last measurement …
S_TC = STATE.add("tc")  # … and the lock's last check
S_AXM = STATE.add("axm")  # the hinge axis's heading measurement (rad), its variance (inf: none) and
S_AXV = STATE.add("axv")  # … whether it is known only up to a half turn (1)
S_AXH = STATE.add("axh")
S_REFUTED = STATE.add("refuted")  # 1 while the last axis fit found rows no such joint (or two alike) fits
S_GRID = STATE.add("grid", GRID_BINS)
STATE_SIZE = STATE.size
STARTED = S_STARTED
"""Index in :attr:`JointTracker.state`: > 0 while the relative-orientation filter holds a lock."""

SEARCHING, TRACKING, CONVERGED, LOST = 0, 1, 2, 3
"""The lock's status per sample: no lock (the grid still looks); a lock not confirmed yet; a confirmed lock;
a sensor without data for ``lost_after`` (the lock, if any, must be confirmed again)."""
WHY_NONE, WHY_RESIDUALS, WHY_OTHER_HEADING, WHY_GAP = 0, 1, 2, 3
"""Why the last lock was dropped or unconfirmed: never was; the joint's innovations stopped agreeing with it;
another heading explained the data ``confirm_ratio`` times better; a sensor was lost."""

__all__ = [
    "CONVERGED",
    "GRID_BINS",
    "LOST",
    "PARAMS",
    "P_ACC_NOISE",
    "P_ACQUIRED_SIGMA",
    "P_AXIS_NOISE",
    "P_AXIS_RATE_NOISE",
    "P_CONFIRM_EVIDENCE",
    "P_CONFIRM_RATIO",
    "P_CONFIRM_WIDTH",
    "P_CONVERGED_SIGMA",
    "P_CORRELATION",
    "P_GAP_RATE",
    "P_GATE",
    "P_GRID_FLOOR",
    "P_GRID_PERIOD",
    "P_HEADING_DRIFT",
    "P_HIGH_PASS",
    "P_HINGE_FLOOR",
    "P_JOINT_NOISE",
    "P_JOINT_TILT_RATE",
    "P_LOST_AFTER",
    "P_MAG_HEADING_DRIFT",
    "P_MEASURE_PERIOD",
    "P_MIN_HORIZONTAL",
    "P_NIS_CAP",
    "P_NIS_CONFIRM",
    "P_NIS_LIMIT",
    "P_NIS_WINDOW",
    "P_NORTH_CORRELATION",
    "P_NORTH_REJECT",
    "P_NORTH_TRUST",
    "P_NORTH_WINDOW",
    "P_OUTLIER",
    "P_OUTSIDE_VAR",
    "P_OWN_HEADING_NOISE",
    "P_OWN_TILT_NOISE",
    "P_REL_DRIFT",
    "P_RIGID_LAG",
    "P_RIGID_NOISE",
    "P_RIGID_RATE",
    "P_RIGID_SHARE",
    "P_RIGID_TOL",
    "P_TILT_SIGMA",
    "SEARCHING",
    "STARTED",
    "STATE",
    "STATE_SIZE",
    "S_AXH",
    "S_AXM",
    "S_AXV",
    "S_DELTA",
    "S_DIFFUSE",
    "S_EVIDENCE",
    "S_FRESH",
    "S_GRID",
    "S_HAVE_PREV",
    "S_LAST",
    "S_LP1",
    "S_LP2",
    "S_NIS",
    "S_NIS_TIME",
    "S_NORTH",
    "S_NORTH_EXCESS",
    "S_P",
    "S_RATIO",
    "S_REFUTED",
    "S_REL",
    "S_STARTED",
    "S_STATUS",
    "S_T",
    "S_TC",
    "S_TG",
    "S_TM",
    "S_VAR",
    "S_W1",
    "S_W2",
    "S_WHY",
    "S_WM1",
    "S_WM2",
    "TRACKING",
    "WHY_GAP",
    "WHY_NONE",
    "WHY_OTHER_HEADING",
    "WHY_RESIDUALS",
]
