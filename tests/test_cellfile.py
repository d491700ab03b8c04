"""The cell file loader: plans/cell.toml loads, the toolpath frame maps both ways, bad files are one clear line."""

from __future__ import annotations

import numpy as np
import pytest

from cellrt.errors import BadInput
from drivers import cellfile

GOOD = open("plans/cell.toml").read()


def test_the_shipped_cell_file_loads():
    cell = cellfile.load("plans/cell.toml")
    assert cell.arm.host == "192.0.2.10" and cell.vicon.subject == "coupon" and cell.gripper_host == cell.arm.host
    f = cell.arm.toolpath_frame
    pose = f.pose(60.0, -12.5)
    assert np.allclose(pose[:3], [0.40, -0.14, 0.2875]) and pose[3:] == f.tcp_rotvec
    assert np.allclose(f.yz(pose), (60.0, -12.5))
    assert np.allclose(f.pose(0.0, 0.0)[:3], cell.arm.home_pose[:3])


@pytest.mark.parametrize(
    ("old", "new", "where", "problem"),
    [
        ('host = "192.0.2.10"', "", "arm", "missing required field `host`"),
        ("frequency_hz = 500.0", "frequency_hz = 5000.0", "arm.frequency_hz", "<= 500"),
        ("servo_gain = 300.0", 'servo_gain = "high"', "arm.servo_gain", "Expected `float`"),
        ("z_min_mm = -60.0", "z_min_mm = 40.0", "arm.z_min_mm", "must be below"),
        ("y_axis = [0.0, 1.0, 0.0]", "y_axis = [0.0, 2.0, 0.0]", "arm.toolpath_frame.y_axis", "unit vector"),
        ("z_axis = [0.0, 0.0, 1.0]", "z_axis = [0.0, 1.0, 0.0]", "arm.toolpath_frame", "orthogonal"),
        ("home_pose = [0.40, -0.20, 0.30", "home_pose = [400.0, -200.0, 300.0", "arm.home_pose", "metres, not mm"),
        ("free_output = 1 ", "free_output = 0 ", "gripper.free_output", "different digital outputs"),
        ("reference_input = 0 ", "reference_input = 9 ", "gripper.reference_input", "<= 7"),
        ("settle_s = 0.2", "settle_s = 0.2\nspeed = 3", "vicon.speed", "unknown key"),
        ("[vicon]", "[vicon]\nhost2 = 1", "vicon.host2", "unknown key"),
        ("origin_m = [0.40, -0.20, 0.30]", "origin_m = [0.40, nan, 0.30]", "arm.toolpath_frame.origin_m", "finite"),
    ],
)
def test_a_bad_cell_file_is_one_line_naming_the_key(old, new, where, problem):
    assert old in GOOD
    with pytest.raises(BadInput) as e:
        cellfile.loads(GOOD.replace(old, new, 1), "cell.toml")
    assert str(e.value).startswith(f"cell.toml: {where}"), str(e.value)
    assert problem in str(e.value) and "\n" not in str(e.value)


def test_missing_and_broken_files():
    with pytest.raises(BadInput, match="nowhere.toml: cell file not found"):
        cellfile.load("nowhere.toml")
    with pytest.raises(BadInput, match="not valid TOML"):
        cellfile.loads("[arm", "x.toml")
