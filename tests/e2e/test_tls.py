"""End to end over Modbus/TCP Security: `pivotd run` (embedded config, simulated cell) with a
TLS listener only, a full pivot calibration by pivotd's PlcClient with the operator
certificate, a monitor refused a Start, and `pivotd status --tls` reading the result."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from pivotd.config import default_config_path
from pivotd.plc import client as plc
from pivotd.plc import tls

from .e2e_support import REPO, SCENES, DaemonProc, error_um, run, true_tcp_mm

pytestmark = pytest.mark.slow

SCENE = SCENES / "small-frames.yaml"
MAX_ERROR_UM = 10.0


def test_calibration_over_tls_with_roles(tmp_path: Path) -> None:
    files = tls.make_certs(tmp_path / "pki")
    tls_keys = (f"plc.tls={{cert: {files['server'].cert}, key: {files['server'].key}, "
                f"ca: {files['ca'].cert}, port: 0}}")
    daemon = DaemonProc(tmp_path, default_config_path(), [
        "plc.port=0", "plc.plain_tcp=false", tls_keys, f"sim.scene={SCENE}",
        f"state_dir={tmp_path / 'state'}", "logging.level=INFO"], name="daemon")

    def ctx(role: str) -> object:
        return tls.client_context(files["ca"].cert, files[role].cert, files[role].key)

    try:
        # DaemonProc.start() waits for the plain port's ready line; parse the TLS one here
        super(DaemonProc, daemon).start()
        match = daemon.wait_for(r"ready: PLC server on TLS 127\.0\.0\.1:(\d+)", stream="err",
                                timeout=60.0)
        port = int(match.group(1))

        async def body() -> plc.PlcResult:
            async with plc.PlcClient("127.0.0.1", port, tls=ctx("monitor")) as monitor:
                status = await monitor.check_map()
                assert status.state == plc.STOPPED
                with pytest.raises(plc.ModbusExceptionError) as info:
                    await monitor.write_words(plc.CMD_CODE, [plc.CMD_RESET, 1, 0, 0])
                assert info.value.exception_code == 1
            async with plc.PlcClient("127.0.0.1", port, tls=ctx("operator")) as operator:
                result = await operator.calibrate(1, timeout_s=90)
                good = await operator.read_last_good()
            assert good.seq == result.seq and good.tcp_mm == result.tcp_mm
            return result

        result = run(body(), timeout=150)
        assert result.code == 0
        assert error_um(result.tcp_mm, true_tcp_mm(SCENE)) < MAX_ERROR_UM
        assert re.search(r"role monitor\) refused: FC16 to 17-20: exception 01",
                         daemon.log())
        out = subprocess.run(
            [sys.executable, "-m", "pivotd", "status", "--set", f"sim.scene={SCENE}",
             "--set", f"state_dir={tmp_path / 'state'}", "--tls", "--port", str(port),
             "--cert", str(files["monitor"].cert), "--key", str(files["monitor"].key),
             "--ca", str(files["ca"].cert), "--json"],
            capture_output=True, text=True, cwd=REPO, timeout=60)
        assert out.returncode == 0, out.stderr
        report = json.loads(out.stdout)
        assert report["state_name"] == "Complete" and report["result"]["seq"] == result.seq
        assert report["last_good"]["seq"] == result.seq
        assert report["history"]["tools"]["1"]["last_good"]["seq"] == result.seq
    finally:
        daemon.stop()
