"""Moved to pivotd.plc.client; this re-export keeps ``from pivotd import plc_client`` working."""

from pivotd.plc.client import *  # noqa: F403
from pivotd.plc.client import (  # noqa: F401
    LastGood,
    PlcClient,
    PlcClientError,
    PlcResult,
    Status,
    next_seq,
)
