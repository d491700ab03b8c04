"""The secured multi-host setup end to end: a whole dry run on TLS + mutual TLS + access control.

plans/cell-tls.json5 itself, moved to a free loopback port, with certificates from
scripts/make-certs.sh for every process the dry run starts. The router admits only TLS; every
process presents its own certificate; the rules are the role table's.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import json5
import procs
import pytest

from cellrt.bus.session import Bus, BusConfig
from cellrt.errors import BusError
from cellrt.logs import audit

ROOT = Path(__file__).resolve().parent.parent
NODES = ["runtime", "recorder", "arm", "vicon", "gripper", "plant", "launcher", "operator"]


@pytest.fixture(scope="module")
def tls_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("tls-cell")
    r = subprocess.run(["bash", str(ROOT / "scripts" / "make-certs.sh"), str(d / "certs"), *NODES],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    ep = f"tls/127.0.0.1:{procs.free_port()}"
    raw = json5.loads((ROOT / "plans" / "cell-tls.json5").read_text())
    raw["router"], raw["listen"] = ep, [ep]
    # TLS costs CPU on every link: on a 2-core machine shared with other test runs a starved process
    # can miss a 1 s lease, which faults the job (rightly). This test is about TLS, mTLS and the
    # rules end to end; the lease is tested elsewhere (tests/faults).
    raw["lease_ms"] = 5000
    (d / "cell.json5").write_text(json.dumps(raw, indent=1))
    return d / "cell.json5"


@pytest.mark.timeout(300)
def test_a_whole_dry_run_on_tls_mtls_and_access_control(tls_file, tmp_path):
    log = tmp_path / "tls.mcap"
    r = subprocess.run([sys.executable, "-m", "cellrt.cli", "dry-run", "--bus-config", str(tls_file), "--quiet",
                        "--log", str(log)], capture_output=True, text=True, timeout=280, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    summary, _ = audit.audit(log)
    assert summary["integrity_ok"] and summary["complete"] and summary["outcome"] == "done", summary["problems"]
    assert len(summary["cycles"]) >= 1 and summary["channels"]["cell/cell1/runtime/command"] > 10


@pytest.mark.timeout(120)
def test_fake_cell_up_on_the_tls_file_listens_only_tls(tls_file):
    up = procs.cellrt("fake-cell", "up", "--bus-config", str(tls_file))
    try:
        assert b"up on tls/" in up.stdout.readline()
        ep = BusConfig.from_file(tls_file).connect[0]
        with pytest.raises(BusError, match="cannot open the bus"):  # no silent plain TCP beside it
            Bus(BusConfig.client(ep.replace("tls/", "tcp/"), connect_timeout_ms=1000), "cell1", "runtime").open()
        with Bus(BusConfig.from_file(tls_file), "cell1", "launcher") as bus:
            assert bus.wait_for({"arm", "vicon", "gripper", "plant"}, 30.0) == set()
    finally:
        assert procs.stop(up, timeout=20) == 0
