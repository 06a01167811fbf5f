"""Generated requests from the OpenAPI schema (schemathesis) find no server error."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from svc_harness import KEYS

pytestmark = pytest.mark.slow


def test_openapi_schema_fuzzing_finds_no_server_error(api_url: str, tmp_path: Path) -> None:
    st = Path(sys.executable).with_name("st")
    result = subprocess.run(
        [
            str(st),
            "--config-file",
            str(Path(__file__).with_name("schemathesis.toml")),
            "run",
            f"{api_url}/openapi.json",
            # Every check: status codes, headers and bodies as documented, no server error.
            "--checks",
            "all",
            # Bounded for CI: the whole run stops after this many seconds.
            "--max-time",
            "90",
            # Its own key: whatever the fuzzer creates or deletes, other tenants never see.
            "-H",
            f"Authorization: Bearer {KEYS['fuzz']}",
            "--max-examples",
            "30",
            "--seed",
            "1",
            "--workers",
            "1",
            "--no-color",
            "--generation-database",
            "none",
            "--report",
            "junit",
            "--report-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout[-6000:] + result.stderr[-2000:]
    assert "generated" in result.stdout
    # The server is still healthy after it all.
    assert httpx.get(f"{api_url}/readyz").status_code == 200
