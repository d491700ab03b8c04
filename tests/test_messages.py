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
