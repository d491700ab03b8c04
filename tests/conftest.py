from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import procs  # noqa: E402

# The modules whose tests start real processes against real-time deadlines (a router, a fake or
# protocol-level cell, whole dry runs): on a shared 2-core machine one of them may miss a deadline
# for reasons outside the code, so each may run once more, and the summary names it. Every other
# test is deterministic and never reruns.
REALTIME_MODULES = {
    "test_bus", "test_cpu_latency", "test_dry_run", "test_fake_cell", "test_node", "test_protocol_cell",
    "test_protocol_fakes", "test_protocol_run", "test_recorder", "test_recorder_inputs", "test_resume",
    "test_security", "test_authority", "test_tls_cell", "test_soak", "test_ur_driver", "test_vicon_driver",
    "test_gripper_driver", "test_one_job_one_log", "test_live", "test_operator", "test_verdict",
    "test_log_integrity", "test_audit", "test_replay", "test_export", "test_report", "test_battery",
    "test_fault_device", "test_fault_driver_hang", "test_fault_driver_kill", "test_fault_failsafe",
    "test_fault_network", "test_fault_recorder", "test_fault_runtime", "test_fault_writer", "test_corpus",
    "test_cli_details",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.stem in REALTIME_MODULES or item.get_closest_marker("realtime"):
            item.add_marker(pytest.mark.realtime)
            item.add_marker(pytest.mark.flaky(reruns=1, reruns_delay=1))


@pytest.fixture
def bus_endpoint() -> str:
    return procs.endpoint()


@pytest.fixture
def router(bus_endpoint):
    p = procs.start_router(bus_endpoint)
    yield bus_endpoint
    procs.stop(p)


@pytest.fixture(autouse=True)
def _no_leftover_processes():
    yield
    procs.stop_all()


def pytest_terminal_summary(terminalreporter):
    """A rerun passed test's first failure, in full: the summary otherwise names it only, and a
    realtime test that misses a deadline now and then is diagnosed from what it said then."""
    for rep in terminalreporter.stats.get("rerun", []):
        terminalreporter.write_sep("-", f"first failure of {rep.nodeid} (it was rerun)")
        terminalreporter.write_line(rep.longreprtext[-4000:])
