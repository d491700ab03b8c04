"""The recorder never opens a path it read from the bus: what it attaches comes from its launcher.

A plain zenoh client (no cellrt code) publishes a JobMetadata naming a private file before the
runtime's; the recorder (`cellrt record`, started as a launcher starts it) attaches nothing of
that file, keeps the real job's metadata as the log's job record, and writes the log 0600.
"""

from __future__ import annotations

import json
import os
import stat
import time
from pathlib import Path

import procs
import pytest
import zenoh

from cellrt import messages as m
from cellrt.bus.session import Bus, BusConfig
from cellrt.logs.logread import LogState, iter_log, read_attachment
from cellrt.twin import twinfile

ROOT = Path(__file__).resolve().parent.parent
TWIN = ROOT / "plans" / "twins" / "default.twin.npz"
CELL = "cell1"


def plain_client(ep: str) -> zenoh.Session:
    c = zenoh.Config()
    for k, v in {"mode": "client", "connect/endpoints": [ep], "scouting/multicast/enabled": False}.items():
        c.insert_json5(k, json.dumps(v))
    return zenoh.open(c)


@pytest.mark.timeout(90)
def test_a_forged_job_metadata_naming_a_file_attaches_nothing(router, tmp_path):
    secret = tmp_path / "id_ed25519"
    secret.write_bytes(b"-----BEGIN OPENSSH PRIVATE KEY----- not for any log\n")
    secret.chmod(0o600)
    out = tmp_path / "logs" / "job.mcap"
    rec = procs.cellrt("record", "--bus", router, "--cell-id", CELL, "--out", str(out),
                       "--job-id", "job-real", "--twin", str(TWIN))
    with Bus(BusConfig.client(router), CELL, "probe") as probe:
        assert probe.wait_for({"recorder"}, 20.0) == set(), "the recorder never came up"
    twin_hash = twinfile.file_hash(TWIN)
    forged = m.JobMetadata(job_id="job-forged", name="x", cell_id=CELL, software_version="0",
                           plan_toml='[job]\nname = "forged"\n', twin_path=str(secret), twin_hash=twin_hash)
    real = m.JobMetadata(job_id="job-real", name="real", cell_id=CELL, software_version="0",
                         plan_toml='[job]\nname = "real"\n', twin_path=str(secret), twin_hash=twin_hash)
    s = plain_client(router)
    try:
        s.put(f"cell/{CELL}/runtime/job", m.encode(forged), attachment=b"JobMetadata")
        time.sleep(0.3)
        s.put(f"cell/{CELL}/runtime/job", m.encode(real), attachment=b"JobMetadata")
        time.sleep(0.5)
    finally:
        s.close()
    assert procs.stop(rec) == 0
    st = LogState(path=out)
    jobs = [json.loads(x.data)["job_id"] for x in iter_log(out, st) if x.type_name == "JobMetadata"]
    assert jobs == ["job-forged", "job-real"]  # both are in the log, as the bytes they were
    job_records = [d for name, d in st.metadata if name == "job"]
    assert [d["job_id"] for d in job_records] == ["job-real"]
    # The only twin in the log is the launcher's file; nothing of the private file anywhere.
    assert [a[0] for a in st.attachments].count("twin.npz") == 1
    assert read_attachment(out, "twin.npz") == TWIN.read_bytes()
    assert secret.read_bytes() not in out.read_bytes()
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o600


@pytest.mark.timeout(90)
def test_without_a_twin_from_its_launcher_the_recorder_attaches_none(router, tmp_path):
    out = tmp_path / "job.mcap"
    rec = procs.cellrt("record", "--bus", router, "--cell-id", CELL, "--out", str(out))
    with Bus(BusConfig.client(router), CELL, "runtime") as rt:
        assert rt.wait_for({"recorder"}, 20.0) == set()
        rt.publish(f"cell/{CELL}/runtime/job", m.JobMetadata(
            job_id="j", name="j", cell_id=CELL, software_version="0", twin_path=str(TWIN),
            twin_hash=twinfile.file_hash(TWIN)))
        time.sleep(0.5)
    assert procs.stop(rec) == 0
    st = LogState(path=out)
    list(iter_log(out, st))
    assert [a[0] for a in st.attachments] == []  # the path in the message is never opened
    assert [d["job_id"] for name, d in st.metadata if name == "job"] == ["j"]
