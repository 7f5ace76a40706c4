"""Running the independent OPC UA client (node-opcua, tests/opcua/node/client.js).

node-opcua comes from npm into a cache folder (``$PIVOTD_NODE_OPCUA_DIR``, default
``~/.cache/pivotd/node-opcua``): .ci/run installs it there from tests/opcua/node/package.json
and package-lock.json (``npm ci``). Outside CI a machine without node or the package skips the
test; with CI set it fails, as tests/needs.py does for the other programs.
"""

from __future__ import annotations

import asyncio
import json
import os
from pathlib import Path
from typing import Any

import pytest

from tests.needs import in_ci, require_binary

HERE = Path(__file__).resolve().parent / "node"


def cache_dir() -> Path:
    default = Path.home() / ".cache" / "pivotd" / "node-opcua"
    return Path(os.environ.get("PIVOTD_NODE_OPCUA_DIR", default))


def require_node_opcua() -> tuple[str, Path]:
    """(the node binary, the node_modules folder holding node-opcua)."""
    node = require_binary("node", "nodejs")
    modules = cache_dir() / "node_modules"
    if not (modules / "node-opcua" / "package.json").is_file():
        command = (f"mkdir -p {cache_dir()} && cp {HERE}/package.json {HERE}/package-lock.json "
                   f"{cache_dir()}/ && (cd {cache_dir()} && npm ci)")
        if in_ci():
            pytest.fail(f"node-opcua is not installed in {modules} but CI is set: .ci/run "
                        f"must install it ({command})", pytrace=False)
        pytest.skip(f"node-opcua not installed ({command}); in CI this test fails instead")
    return node, modules


async def run_client(settings: dict[str, Any], timeout: float = 60.0) -> dict[str, Any]:
    """Run client.js with ``settings`` (see its header); its JSON answer."""
    node, modules = require_node_opcua()
    env = dict(os.environ, NODE_PATH=str(modules))
    process = await asyncio.create_subprocess_exec(
        node, str(HERE / "client.js"), json.dumps(settings), env=env,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    try:
        stdout, stderr = await asyncio.wait_for(process.communicate(), timeout)
    finally:
        if process.returncode is None:
            process.kill()
            await process.wait()
    lines = [line for line in stdout.decode().splitlines() if line.startswith("{")]
    assert lines, f"node client printed no answer: {stdout.decode()!r} {stderr.decode()[-2000:]}"
    answer = json.loads(lines[-1])
    assert "fatal" not in answer, answer["fatal"]
    return answer
