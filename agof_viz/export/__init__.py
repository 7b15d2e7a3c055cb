"""Export a recording for other tools: OpenSense orientations (.sto), joint angles (.csv, .mot), BVH, and
the OpenSim bundle (``opensense``: a folder IMUPlacer and IMU IK run as given, docs/kinematics.md §6).

Why: OpenSim/OpenSense, spreadsheets and animation tools each want their own file, and each silently
misreads a wrong frame or unit, so every writer here follows ``docs/kinematics.md`` (§3 .sto,
§4 BVH), has a reader written to the same text, and the tests read each file back.

Frames and units:

* **Ground** (``.sto`` and ``.bvh``), Y up. With a limb calibration it is the body frame fixed at
  calibration: X the direction the subject faced, Y up, Z to the subject's right — OpenSim's ground
  convention (model facing +X), so IMUPlacer needs no heading correction and
  ``sensor_to_opensim_rotations`` stays ``0 0 0``. Without one: ENU turned by R_x(−90°) (X east, Y up,
  Z south), which is docs/kinematics.md §3's ``sensor_to_opensim_rotations = (−π/2, 0, 0)`` already applied.
  The rotation used is written in the ``.sto`` header (``ground_from_enu=w,x,y,z``) and given by
  :func:`ground_from_enu`, so ``q_enu = ground_from_enu* ⊗ q_file``.
* ``.sto``: one ``<body>_imu`` column per sensor (``humerus_r_imu`` for sensor 0, ``radius_r_imu`` for
  sensor 1, ``_l`` on a left arm; the forearm sensor sits at the wrist and turns with pronation, so it
  is the radius), cells ``w,x,y,z`` = sensor → ground. It starts at the limb calibration (the N-pose)
  when there is one, else where every filter is initialised: IMUPlacer registers the first row.
* Joint angles (``.csv``, ``.mot``): degrees, the names of ``UpperLimb.pose().angles`` (sequences in
  ``agof_viz.limb``); an angle that is not valid on a row (:mod:`agof_viz.validity`: searching, not
  converged, sensor lost, calibration not ready, gimbal lock) is an empty cell / ``nan``, and beside each
  angle ``<angle>_valid`` says why: the reason code in ``.csv`` (``ok`` when valid), 1 (valid) or 0 in
  ``.mot`` (OpenSim reads only numbers; its header explains the codes). ``.sto``: the header's
  ``invalid_stretches`` names each stretch a sensor sent nothing for longer than ``STALE_AFTER`` (its
  last orientation is held there, or the rows are missing).
* BVH: ROOT ``RightUpperArm`` (the shoulder, at the origin) → JOINT ``RightForeArm`` → End Site (the
  wrist); rest pose = N-pose (arm hanging along −Y); rotations ``Zrotation Xrotation Yrotation``
  (R = Rz·Rx·Ry, local, degrees; on a right arm the elbow's are the ISB elbow angles); m or cm.

Times: seconds since the recording's first sample (:attr:`agof_viz.offline.Trial.t0`), the timeline's 0,
as the session's own files count them; every header says so (``time_base``) and gives the source's clock
at that 0 (``source_t0``); a BVH's frame 0 is at the first row's time (the log says which). Every format
uses the one timeline of the offline path (:mod:`agof_viz.offline`: the forearm sensor's timestamps, the
upper arm's last sample at or before).

Where: ``exports/NAME.sto``, ``exports/NAME.joint-angles.csv``, ``exports/NAME.mot``, ``exports/NAME.bvh``
beside the recording (:meth:`agof_viz.recordings.format.SessionPaths.export`), never beside the session's own
``NAME.angles.csv``.

What is exported: a session's estimates **as recorded** (the timeline player shows the same ones), the
joint angles computed from them with the recorded limb calibration; a recording without estimates is
filtered here. ``refilter`` (``--refilter``) re-filters instead. Either way the log and, where the
format has a header (``.sto``, ``.mot``, ``.joint-angles.csv``), the file say where the estimates came from
and with which parameters (``estimates`` key).
"""

from __future__ import annotations

from agof_viz.export.bvh import BVH_CHANNELS, write_bvh
from agof_viz.export.command import main
from agof_viz.export.common import ENU_TO_OPENSIM, TIME_BASE, VALID_SUFFIX, ground_from_enu
from agof_viz.export.csv import read_angles_csv, read_angles_validity, write_angles_csv
from agof_viz.export.mot import MOT_VALIDITY, read_mot, write_mot
from agof_viz.export.session import FORMATS, OUTPUT_SUFFIX, default_output, export_session, time_origin
from agof_viz.export.sto import OPENSIM_VERSION, STO_VERSION, read_sto, write_sto

__all__ = ["BVH_CHANNELS", "ENU_TO_OPENSIM", "FORMATS", "MOT_VALIDITY", "OPENSIM_VERSION", "OUTPUT_SUFFIX",
           "STO_VERSION", "TIME_BASE", "VALID_SUFFIX", "default_output", "export_session", "ground_from_enu",
           "main", "read_angles_csv", "read_angles_validity", "read_mot", "read_sto", "time_origin",
           "write_angles_csv", "write_bvh", "write_mot", "write_sto"]
