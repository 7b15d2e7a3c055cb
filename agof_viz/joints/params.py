"""The tracker's tunables: units, defaults and meaning, in one place (the kernel and the fits read them)."""

from __future__ import annotations

import math

REFIT = 2.0
"""Seconds between two lever-arm fits while they still change …"""
REFIT_MAX = 16.0
"""… doubling up to this while they stay within ``LEVER_STEADY``."""
LEVER_STEADY = 0.005
FIT_WINDOW = 60.0
"""Seconds of the most recent motion each fit uses."""
FIT_RATE = 25.0
"""Hz: the lever-arm fit's samples are decimated to this (the lever arms change with the mounting, not the
motion)."""
LEVER_MAX = 1.0
"""Metres: a lever arm longer than this is no segment's; the fit is refused."""
FIT_MOTION = 2.0
"""s of motion a lever-arm fit needs before its answer is used."""
AXIS_REFIT = 5.0
"""s between two fits of a hinge's or an elbow's axes."""
AXIS_RATE = 12.5
"""Hz: the axis fit's samples are decimated to this …"""
AXIS_ROWS = 400
"""… and to at most this many (evenly spread over the window): the fit's cost is in its rows."""
AXIS_EVALS = 20
"""Residual evaluations a warm-started axis fit may take."""
AXIS_PLANAR = 0.1
"""A fit is used only when what the axes leave unexplained is below this share of the relative rate."""
QUICK_PERIOD = 0.25
"""s between two updates of an elbow's quick flexion axis (until the axes are fitted)."""
QUICK_RATE = 0.5
"""rad/s: the relative rate off the pronation axis that counts as flexing …"""
QUICK_MOTION = 0.2
"""… for this many seconds before the quick flexion axis is used …"""
QUICK_PLANAR = 0.05
"""… and only while the rate's energy off its main axis stays below this share (a flexion, not a
pronation or a shoulder motion leaking through an error of the relative orientation)."""

HEADING_DRIFT = math.radians(0.3)
"""rad/√s: how fast the heading offset may wander (the two gyros' bias difference about the vertical)."""
ACC_NOISE = 0.5
"""m/s²: the noise of a horizontal joint-centre acceleration during acquisition."""
MIN_HORIZONTAL = 0.2
"""m/s²: a sample whose horizontal joint acceleration is weaker than this says nothing about δ."""
HIGH_PASS = 1.0
"""s: during acquisition the horizontal joint accelerations are high-passed with this time constant in each
earth frame, so a tilt error's slowly varying gravity leak (g·ε, 0.34 m/s² per 2°) is not read as heading."""
CORRELATION = 0.2
"""s: successive samples' errors are far from independent (soft tissue, the filters' own errors); the
filters count one independent measurement per this long."""
MAG_PRIOR = math.radians(10.0)
"""rad: how far apart two magnetometer-referenced headings are taken to start (indoors the field differs
between the sensors by this much)."""
ACQUIRED_SIGMA = math.radians(20.0)
"""rad: the relative-orientation filter takes over once acquisition knows δ this well (its linearisation
holds from there)."""
TILT_SIGMA = math.radians(3.0)
"""rad: the relative tilt's uncertainty when it takes over (the two filters' tilt errors)."""
REL_DRIFT = 0.02
"""rad/√s: the relative orientation's random walk (both gyros' noise and the biases left to them)."""
JOINT_NOISE = 0.3
"""m/s²: the noise of j₁ − R(rel) j₂ (sensor noise, ω̇ from differences, soft tissue, lever-arm error)."""
GATE = 3.0
"""A joint-acceleration residual beyond this many standard deviations is shrunk to it (an impact)."""
RIGID_TOL = 0.05
"""rad/s: while the joint does not move, both rates' magnitudes and vertical parts agree to within this …"""
RIGID_SHARE = 0.05
"""… plus this share of the rate (the filters' tilt errors tip the vertical part: 3° ≈ 5 %)."""
RIGID_RATE = 0.5
"""rad/s: the horizontal rate a rigid sample needs to tell the heading between the frames."""
RIGID_NOISE = 0.05
"""rad/s: the noise of ω₁ − R(rel) ω₂ while the joint does not move (gyro noise, soft tissue) …"""
RIGID_LAG = 0.01
"""… plus ω̇ times this (s): the two sensors' samples, or their gyros' filters, a little apart in time."""
AXIS_NOISE = 0.06
"""rad: the joint's axis constraints on the orientation (slack in the joint, the fitted axes' error)."""
AXIS_RATE_NOISE = 0.3
"""rad/s: the relative rate's part off the joint's axes (gyro noise, slack, axis error)."""
MEASURE_PERIOD = 0.008
"""s: the shortest time between two measurement updates (every sample up to 125 Hz)."""
GAP_RATE = 1.0
"""rad/s: how fast the relative orientation may change unseen while a sensor is missing."""
OWN_TILT_NOISE = math.radians(3.0)
"""rad: how far the two sensors' own verticals, seen through rel, may disagree (their tilt errors)."""
OWN_HEADING_NOISE = math.radians(5.0)
"""rad: how far the two sensors' norths, seen through rel, may disagree with both magnetometers, at least …"""
NORTH_TRUST = 8.0
"""… and at least this many times their recent RMS disagreement with the joint alone (the shadow filter,
which does not use them) beyond the joint's own uncertainty: where the field differs between the two
sensors (near iron, a magnet) the joint carries the relative heading, where it is the same the norths
hold it (the arm still)."""
NORTH_WINDOW = 2.0
"""s: the time constant of that recent disagreement."""
CONVERGED_SIGMA = math.radians(3.0)

