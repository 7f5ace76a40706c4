"""pivotd's own objects beside the PackML machine (namespace PIVOTD): StartJob, the state and
command words of the register map, device health, the result block, and the tool table with
each tool's last good result. Rows of the node table (pivotd.opcua.table)."""

from __future__ import annotations

from collections.abc import Iterator

from pivotd.opcua.model import (
    BASE_ANALOG_TYPE,
    BASE_DATA_VARIABLE,
    BASE_OBJECT_TYPE,
    FOLDER_TYPE,
    OBJECTS_FOLDER,
    PIVOTD,
    Node,
    _s,
)


def _var(path: str, name: str, data_type: str, source: str, doc: str, unit: str = "",
         writable: bool = False) -> Node:
    parent = path.rsplit(".", 1)[0] if "." in path else "Pivotd"
    return Node(_s(path), f"{PIVOTD}:{name}", "Variable", _s(parent), "HasComponent",
                BASE_ANALOG_TYPE if unit else BASE_DATA_VARIABLE, data_type, source=source,
                unit=unit, writable=writable, doc=doc)


U16, U32, F64, BOOL, TEXT, TIME = "i=5", "i=7", "i=11", "i=1", "i=12", "i=13"

#: the result block and the last-good block: (BrowseName, record key, index into a list or
#: -1, data type, unit, meaning); the same record keys as the PLC register table
RESULT_FIELDS: tuple[tuple[str, str, int, str, str, str], ...] = (
    ("Seq", "seq", -1, U16, "", "sequence number of the Start that produced the result"),
    ("Code", "code", -1, U16, "", "0 ok, else the error code the job failed with"),
    ("Message", "message", -1, TEXT, "", "ok, or what went wrong"),
    ("JobId", "job_id", -1, U16, "", "job of the result"),
    ("ToolId", "tool_id", -1, U16, "", "tool of the result"),
    ("TcpX", "tcp_mm", 0, F64, "mm", "TCP x: flange -> pivot (flange frame)"),
    ("TcpY", "tcp_mm", 1, F64, "mm", "TCP y"),
    ("TcpZ", "tcp_mm", 2, F64, "mm", "TCP z"),
    ("TcpSigmaX", "tcp_sigma_mm", 0, F64, "mm", "1-sigma uncertainty of TcpX"),
    ("TcpSigmaY", "tcp_sigma_mm", 1, F64, "mm", "1-sigma uncertainty of TcpY"),
    ("TcpSigmaZ", "tcp_sigma_mm", 2, F64, "mm", "1-sigma uncertainty of TcpZ"),
    ("TcpU95", "tcp_u95_mm", -1, F64, "mm", "95 % bound on the 3-D TCP error"),
    ("PivotX", "pivot_mm", 0, F64, "mm", "pivot x in robot base"),
    ("PivotY", "pivot_mm", 1, F64, "mm", "pivot y in robot base"),
    ("PivotZ", "pivot_mm", 2, F64, "mm", "pivot z in robot base"),
    ("Rms", "rms_mm", -1, F64, "mm", "RMS of the per-pose 3-D distances"),
    ("Max", "max_mm", -1, F64, "mm", "largest per-pose 3-D distance"),
    ("PosesUsed", "poses_used", -1, U16, "", "poses the result is computed from"),
    ("Time", "time", -1, TIME, "", "when the job ended (UTC)"),
)
#: the last-good block's subset (the newest code-0 result of a tool)
LAST_GOOD_FIELDS = ("Seq", "JobId", "TcpX", "TcpY", "TcpZ", "TcpU95", "Time")


def pivotd_rows() -> Iterator[Node]:
    yield Node(_s("Pivotd"), f"{PIVOTD}:Pivotd", "Object", OBJECTS_FOLDER, "Organizes",
               BASE_OBJECT_TYPE, doc="pivotd's own objects beside the PackML machine")
    yield Node(_s("Pivotd.StartJob"), f"{PIVOTD}:StartJob", "Method", _s("Pivotd"),
               "HasComponent", method="start_job",
               inputs=(("Job", U16, "1 pivot calibration, 2 verify, 3 camera-to-robot "
                        "calibration, 4 repeatability"),
                       ("Tool", U16, "a tool of the tool table")),
               outputs=(("Seq", U16, "the command's sequence number (Result.Seq of its "
                         "result)"),),
               doc="Start the job for the tool (from Idle): the PackML Start with its job")
    for name, data_type, source, doc, writable, unit in (
        ("State", U16, "reg:STATE", "PackML state number (PackTags, = STATE)", False, ""),
        ("StateName", TEXT, "state_name", "its name", False, ""),
        ("StatusBits", U16, "reg:STATUS_BITS", "STATUS_BITS of the register map", False, ""),
        ("ErrorCode", U16, "reg:ERROR_CODE", "0 none, else docs/error-codes.md", False, ""),
        ("ErrorText", TEXT, "error_text", "the error code's meaning", False, ""),
        ("AckSeq", U16, "reg:ACK_SEQ", "sequence number of the last command taken or "
         "refused", False, ""),
        ("DoneSeq", U16, "reg:DONE_SEQ", "sequence number of the Start whose job ended last",
         False, ""),
        ("Progress", U16, "reg:PROGRESS", "0-100 of the running job", False, "%"),
        ("PoseIndex", U16, "reg:POSE_INDEX", "current pose (1-based; 0 before the first)",
         False, ""),
        ("ActiveJob", U16, "reg:ACTIVE_JOB", "job of the running (or last) Start", False, ""),
        ("ActiveTool", U16, "reg:ACTIVE_TOOL", "tool of the running (or last) Start", False,
         ""),
        ("Job", U16, "reg:JOB", "the job the PackML Start runs (= JOB register)", True, ""),
        ("ToolId", U16, "reg:TOOL_ID", "the tool the PackML Start runs (= TOOL_ID); a write "
         "selects the tool Result shows", True, ""),
        ("HeartbeatIn", U16, "reg:HEARTBEAT_IN", "the PLC's counter (watched when "
         "plc.watchdog_s is set; = HEARTBEAT_IN)", True, ""),
        ("HeartbeatOut", U16, "reg:HEARTBEAT_OUT", "+1 every 100 ms", False, ""),
    ):
        yield _var(f"Pivotd.{name}", name, data_type, source, doc, unit, writable)
    yield Node(_s("Pivotd.Health"), f"{PIVOTD}:Health", "Object", _s("Pivotd"), "HasComponent",
               BASE_OBJECT_TYPE, doc="device health")
    for name, source, doc in (("RobotOk", "bit:ROBOT_OK", "robot driver healthy"),
                              ("CameraXOk", "bit:CAMERA_X_OK", "camera x healthy"),
                              ("CameraYOk", "bit:CAMERA_Y_OK", "camera y healthy"),
                              ("Simulated", "bit:SIMULATED", "the simulated cell"),
                              ("WatchdogTripped", "watchdog", "the PLC heartbeat watchdog "
                               "has expired")):
        yield _var(f"Pivotd.Health.{name}", name, BOOL, source, doc)
    yield Node(_s("Pivotd.Result"), f"{PIVOTD}:Result", "Object", _s("Pivotd"), "HasComponent",
               BASE_OBJECT_TYPE, doc="the result block: the last result of the shown tool")
    yield _var("Pivotd.Result.Valid", "Valid", BOOL, "bit:RESULT_VALID",
               "the block holds a successful result")
    for name, key, index, data_type, unit, doc in RESULT_FIELDS:
        yield _var(f"Pivotd.Result.{name}", name, data_type, f"result:{key}:{index}", doc,
                   unit)
    yield Node(_s("Pivotd.Tools"), f"{PIVOTD}:Tools", "Object", _s("Pivotd"), "HasComponent",
               FOLDER_TYPE, doc="the tool table (read-only), one object per tool: "
                                "Tools.Tool<id>")


def tool_rows(tool_id: int) -> Iterator[Node]:
    """The rows of one tool of the tool table (its object, table values, last good)."""
    base = f"Pivotd.Tools.Tool{tool_id}"
    yield Node(_s(base), f"{PIVOTD}:Tool{tool_id}", "Object", _s("Pivotd.Tools"), "Organizes",
               BASE_OBJECT_TYPE, doc=f"tool {tool_id}")
    for name, data_type, key, unit, doc in (
        ("ToolId", U16, "id:-1", "", "its TOOL_ID"),
        ("Name", TEXT, "name:-1", "", "its name"),
        ("NominalTcpX", F64, "nominal_tcp_mm:0", "mm", "nominal TCP x (flange frame)"),
        ("NominalTcpY", F64, "nominal_tcp_mm:1", "mm", "nominal TCP y"),
        ("NominalTcpZ", F64, "nominal_tcp_mm:2", "mm", "nominal TCP z"),
        ("TipRadius", F64, "tip_radius_mm:-1", "mm", "radius of the spherical tip"),
    ):
        yield _var(f"{base}.{name}", name, data_type, f"tool:{tool_id}:{key}", doc, unit)
    yield Node(_s(f"{base}.LastGood"), f"{PIVOTD}:LastGood", "Object", _s(base),
               "HasComponent", BASE_OBJECT_TYPE, doc="its newest successful result")
    for name, key, index, data_type, unit, doc in RESULT_FIELDS:
        if name in LAST_GOOD_FIELDS:
            yield _var(f"{base}.LastGood.{name}", name, data_type,
                       f"last_good:{tool_id}:{key}:{index}", doc, unit)
