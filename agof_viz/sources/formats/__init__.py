"""Serial wire formats of MARG boards: parsers (bytes → samples + events), detection and encoders.

Three formats are read natively (docs/protocol.md): our ``$MARG``/``$MARR`` line protocol,
PJRC MotionCal's ``Raw:``/``Uni:`` lines, and x-IMU3's ASCII and binary messages. The parsers are pure code
(no port, no clock) so the serial reader, file replay, the virtual board and the tests share one
implementation. Every ``feed`` accepts arbitrary chunks, never raises, keeps at most
:data:`MAX_PENDING` bytes of an unfinished line, and turns each non-blank line into exactly one sample or
one event, so the UI can show honest loss counts. The encoders are the parsers' inverse, for the virtual
board that replays data onto a pseudo-terminal and for round-trip tests.

One module per wire format, parser and encoders together: :mod:`.marg`, :mod:`.motioncal`,
:mod:`.ximu3_ascii` and :mod:`.ximu3_binary` (read mixed by :mod:`.ximu3`); units and line handling in
:mod:`.common`, auto-detection in :mod:`.detect`. Everything public is re-exported here.
"""

from __future__ import annotations

from agof_viz.sources.formats.common import DEG_TO_RAD, GRAVITY, MAX_PENDING, RAD_TO_DEG, Parser
from agof_viz.sources.formats.detect import DETECT_LIMIT, FORMATS, AutoParser, detect_format, make_parser
from agof_viz.sources.formats.marg import (
    MAX_MARG_LINE,
    PAPER_RAW_SCALES,
    MargParser,
    encode_marg,
    marg_header,
    nmea_checksum,
)
from agof_viz.sources.formats.motioncal import (
    MOTIONCAL_SCALES,
    MOTIONCAL_TIME_STEP,
    MotionCalParser,
    encode_motioncal,
)
from agof_viz.sources.formats.ximu3 import XImu3Parser
from agof_viz.sources.formats.ximu3_ascii import encode_ximu3_ascii
from agof_viz.sources.formats.ximu3_binary import encode_ximu3_binary, ximu3_stuff, ximu3_unstuff

__all__ = [
    "DEG_TO_RAD", "DETECT_LIMIT", "FORMATS", "GRAVITY", "MAX_MARG_LINE", "MAX_PENDING", "MOTIONCAL_SCALES",
    "MOTIONCAL_TIME_STEP", "PAPER_RAW_SCALES", "RAD_TO_DEG", "AutoParser", "MargParser", "MotionCalParser",
    "Parser", "XImu3Parser", "detect_format", "encode_marg", "encode_motioncal", "encode_ximu3_ascii",
    "encode_ximu3_binary", "make_parser", "marg_header", "nmea_checksum", "ximu3_stuff", "ximu3_unstuff",
]
