"""`cellrt run PLAN --cell FILE` against the protocol-level fakes: preflight errors are one clear line, and a job runs."""

from __future__ import annotations

import sys

import procs
import pytest
import pyvicon_datastream  # noqa: F401 - the real SDKs are what these tests are about: missing must fail
import rtde_control  # noqa: F401
from test_protocol_fakes import fake_ur, fake_vicon

from cellrt.launch import ProcessGroup
from fakes.cell import start_router
from fakes.protocol_cell import ProtocolCellConfig, free_loopback_host, protocol_cell_file, start_fakes

PLAN = "plans/large-deformation.toml"


def run(*args: str, timeout: float = 60.0) -> tuple[int, str]:
    p = procs.cellrt("run", PLAN, *args)
    try:
        out, err = p.communicate(timeout=timeout)
    finally:
        procs.stop(p)
    return p.returncode, out.decode() + err.decode()


@pytest.mark.timeout(40)
def test_preflight_names_the_device_that_cannot_be_reached(tmp_path):
    cell = tmp_path / "cell.toml"
    ur = free_loopback_host()
    cell.write_text(protocol_cell_file(ur, free_loopback_host({ur}), "cell1", 10.0))
    code, text = run("--cell", str(cell), "--quiet")
    assert code == 1, text
    last = text.strip().splitlines()[-1]
    assert last.startswith("cellrt run: error: preflight: "), last
    assert f"cannot reach the UR controller at {ur}" in last or "cannot reach the Vicon" in last, last


@pytest.mark.timeout(40)
def test_preflight_a_vicon_that_sends_no_frames(tmp_path):
    with fake_ur() as ur, fake_vicon() as vicon:
        vicon("silent")
        cell = tmp_path / "cell.toml"
        cell.write_text(protocol_cell_file(ur.host, vicon.host, "cell1", 10.0))
        code, text = run("--cell", str(cell), "--quiet")
    assert code == 1, text
    assert f"preflight: vicon: the Vicon at {vicon.host} sent no new frame" in text.strip().splitlines()[-1], text


@pytest.mark.timeout(20)
def test_a_cell_file_for_another_cell_is_bad_input(tmp_path):
    cell = tmp_path / "cell.toml"
    cell.write_text(protocol_cell_file("127.0.0.2", "127.0.0.3", "cell9", 10.0))
    code, text = run("--cell", str(cell))
    assert code == 2 and "cell.id: is 'cell9', the plan" in text, text


@pytest.mark.timeout(150)
@pytest.mark.parametrize("vicon_mode", ["coupon", "pairs", "unlabelled"])
def test_a_whole_job_with_cellrt_run(tmp_path, vicon_mode):
    """Each way a cell sets up Tracker (the cell file's vicon.mode, the fake Tracker labelling alike)."""
    ep = procs.endpoint()
    with ProcessGroup(tmp_path) as group:
        start_router(group, ep)
        cell = start_fakes(group, ProtocolCellConfig(ep, "cell1", {}, seed=1, work_dir=tmp_path, vicon_mode=vicon_mode))
        assert f'mode = "{vicon_mode}"' in cell.cell_file.read_text()
        code, text = run("--cell", str(cell.cell_file), "--bus", ep, "--log", str(tmp_path / "run.mcap"), timeout=130)
    # The job ran to its end; its exit code is its verdict (0 tolerance met, 3 not met).
    assert code in (0, 3), text[-3000:]
    assert ("verdict: tolerance met" in text) == (code == 0) and ("verdict: tolerance NOT met" in text) == (code == 3)
    assert "preflight: connecting to the arm" in text and ": done" in text
    print(text[-600:], file=sys.stderr)
