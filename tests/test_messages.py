import json
import math

import jsonschema
import msgspec
import pytest
from samples import all_samples

from cellrt import messages as m
from cellrt import topics
from cellrt.errors import BadInput

SAMPLES = all_samples()


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip_every_type(name):
    msg = SAMPLES[name]
    data = m.encode(msg)
    back = m.decode(data, type(msg))
    assert back == msg
    assert m.encode(back) == data


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_json_schema_accepts_the_message(name):
    msg = SAMPLES[name]
    schema = m.json_schema(type(msg))
    assert schema["type"] == "object" and schema["title"] == name
    jsonschema.validate(json.loads(m.encode(msg)), schema)


def test_schema_rejects_a_short_toolpath():
    schema = m.json_schema(m.Toolpath)
    bad = json.loads(m.encode(SAMPLES["Toolpath"]))
    bad["z_mm"] = bad["z_mm"][:19]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)


@pytest.mark.parametrize(
    "payload, fragment",
    [
        (b'{"y_mm": [0], "z_mm": []}', "length"),
        (b"not json", "not a JSON"),
        (b'{"y_mm": ' + json.dumps([0.0] * 20).encode() + b', "z_mm": ' + json.dumps(["a"] * 20).encode() + b"}", "float"),
        (json.dumps({"y_mm": [0.0] * 20, "z_mm": [0.0] * 20, "extra": 1}).encode(), "unknown field"),
    ],
)
def test_invalid_toolpath_is_one_clear_error(payload, fragment):
    with pytest.raises(BadInput) as e:
        m.decode(payload, m.Toolpath, where="cell/c/arm/toolpath")
    text = str(e.value)
    assert text.startswith("cell/c/arm/toolpath: ")
    assert fragment in text and "\n" not in text


def test_nan_never_travels():
    tp = msgspec.structs.replace(SAMPLES["Toolpath"], z_mm=[math.nan] + [0.0] * 19)
    with pytest.raises(BadInput, match=r"Toolpath.z_mm\[0\]"):
        m.encode(tp)
    # null (what JSON makes of NaN elsewhere) is refused on decode too
    raw = json.loads(m.encode(SAMPLES["Toolpath"]))
    raw["z_mm"][0] = None
    data = json.dumps(raw).encode()
    with pytest.raises(BadInput):
        m.decode(data, m.Toolpath)


class _Ratio(float):
    pass


def _refused(value) -> bool:
    try:
        m._check_finite(value, "x")
    except BadInput:
        return True
    return False


def test_the_fast_finite_check_decides_as_the_full_one():
    import numpy as np

    values = [
        1.0, math.nan, -math.inf, 3, True, None, "nan", b"inf", _Ratio(2.0), _Ratio(math.nan),
        [0.0, [1.0, math.inf]], {"a": 1.0, "b": {"c": math.nan}}, {"a": [1, 2]}, (math.nan,),
        np.float64(math.nan), np.float32(1.5), np.int64(4), np.array([1.0, np.nan]), np.array([[1.0, 2.0]]),
        np.array(math.inf),
        SAMPLES["Toolpath"], msgspec.structs.replace(SAMPLES["Toolpath"], z_mm=[0.0] * 19 + [math.inf]),
        {"tp": [SAMPLES["Toolpath"], msgspec.structs.replace(SAMPLES["Toolpath"], y_mm=[math.nan] * 20)]},
    ]
    for v in values:
        assert m._all_finite(v) == (not _refused(v)), v
    assert sum(map(_refused, values)) == 10  # the cases above do exercise both answers
    for name, msg in SAMPLES.items():
        assert m._all_finite(msg), name


def test_command_action_and_reply_status_are_checked():
    with pytest.raises(BadInput):
        m.validate(msgspec.structs.replace(SAMPLES["Command"], action="Run Toolpath!"))
    with pytest.raises(BadInput):
        m.validate(msgspec.structs.replace(SAMPLES["Reply"], status="maybe"))
    assert SAMPLES["Reply"].ok


def test_topic_keys_follow_the_layout():
    assert topics.ARM_STATE.key("cell1") == "cell/cell1/arm/state"
    assert topics.alive_key("cell1", "vicon") == "cell/cell1/alive/vicon"
    assert topics.command_key("c2", "gripper") == "cell/c2/gripper/cmd"
    assert topics.cell_root("cell1") == "cell/cell1/**"
    assert topics.type_for_key("cell/x/runtime/plan") is m.PlanResult
    assert topics.type_for_key("cell/x/arm/fault") is m.Fault
    assert topics.type_for_key("cell/x/arm/nothing") is None
    with pytest.raises(BadInput):
        topics.ARM_STATE.key("bad/id")
    keys = [t.key("c") for t in topics.TOPICS]
    assert len(keys) == len(set(keys)), "two topics share a key"
