"""Moved: the register map is pivotd.plc.registers, the server pivotd.plc.server.

Kept as a re-export so code written against the old module path (other branches, scripts)
keeps working; it holds no table of its own.
"""

from pivotd.plc.registers import *  # noqa: F403
from pivotd.plc.registers import Bit, RegisterImage  # noqa: F401
from pivotd.plc.rtu import SerialSettings  # noqa: F401
from pivotd.plc.server import AllowList, PlcServer  # noqa: F401
