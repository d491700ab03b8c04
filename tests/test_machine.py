"""The cycle state machine: the table, timeouts as faults, sequence checking, the diagram."""

import struct
import time
from pathlib import Path

import pytest
from transitions import MachineError

from cellrt import machine as mc


class Model(mc.CycleModel):
    def __init__(self):
        super().__init__()
        self.entered = []

    def changed(self, event):
        self.entered.append(self.state)


def run_cycle(model):
    for trigger in ("planned", "homed", "gripped", "streamed", "returned", "released", "captured", "updated"):
        getattr(model, trigger)()


def test_a_whole_job_follows_the_table():
    model = Model()
    mc.build(model, after_state_change="changed")
    model.start()
    model.preflight_ok()
    model.captured_initial()
    run_cycle(model)
    run_cycle(model)
    model.finish()
    assert model.state == "done"
    seq = ["idle", *model.entered]
    assert mc.check_sequence(seq) == (True, "")
    assert seq[4:12] == ["home", "grip", "stream", "return", "release", "capture", "update", "plan"]


def test_no_motion_out_of_order():
    model = Model()
    mc.build(model)
    model.start()
    with pytest.raises(MachineError):
        model.streamed()  # from preflight: not a transition
    assert model.state == "preflight"


def test_pause_only_between_cycles_and_resume_goes_home():
    model = Model()
    mc.build(model)
    model.start()
    model.preflight_ok()
    model.captured_initial()
    model.pause()
    assert model.state == "paused"
    model.resume()
    assert model.state == "home"
    with pytest.raises(MachineError):
        model.pause()  # not mid-cycle


@pytest.mark.parametrize("trigger", ["fault", "abort"])
def test_fault_and_abort_from_every_working_state(trigger):
    for state in (*mc.WORKING, "paused", "idle"):
        model = Model()
        m = mc.build(model, timeouts_s={s: 60.0 for s in mc.WORKING})
        m.set_state(state)
        getattr(model, trigger)()
        assert model.state == ("fault" if trigger == "fault" else "aborted")


def test_state_timeout_is_a_fault():
    model = Model()
    mc.build(model, timeouts_s={"home": 0.2}, after_state_change="changed")
    model.start()
    model.preflight_ok()
    model.captured_initial()
    model.planned()
    time.sleep(0.5)
    assert model.state == "fault" and model.timed_out == "home"


def test_check_sequence_names_the_bad_step():
    ok, why = mc.check_sequence(["idle", "preflight", "capture", "plan", "home", "stream"])
    assert not ok and why == "home -> stream is not a transition of the cycle"


def test_draw_writes_a_png(tmp_path):
    out = mc.draw(tmp_path / "cycle.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_the_docs_diagram_is_the_machine_of_today(tmp_path):
    """docs/cycle.png is drawn from docs/cycle.dot, and that is the DOT of the machine's table now:
    a transition added without `cellrt machine --draw docs/cycle.png` fails here."""
    root = Path(__file__).resolve().parent.parent
    shipped = (root / mc.DIAGRAM_DOT).read_text()
    assert shipped == mc.dot_source(), "docs/cycle.dot is stale: run `cellrt machine --draw docs/cycle.png`"
    for trigger, _, _ in mc.TRANSITIONS:
        assert f"label={trigger}" in shipped or f'label="{trigger}"' in shipped, trigger
    fresh = mc.draw(tmp_path / "cycle.png")
    png = (root / "docs" / "cycle.png").read_bytes()
    size = struct.unpack(">II", png[16:24])  # the IHDR chunk: width, height
    assert size == struct.unpack(">II", fresh.read_bytes()[16:24])
    assert size[0] <= 1000, f"{size[0]} px wide: unreadable at the README's width"


def test_states_and_triggers_are_the_strings_the_log_carries():
    """State and Trigger members equal their logged strings, so an old log's states compare equal to
    them, and a trigger fired through `fire` is the transition the table names."""
    assert [s.value for s in mc.STATES] == ["idle", "preflight", "capture", "plan", "home", "grip", "stream", "return",
                                            "release", "update", "paused", "done", "fault", "aborted"]
    assert mc.State.RETURN == "return" and f"{mc.State.FAULT}" == "fault"
    model = Model()
    mc.build(model, after_state_change="changed")
    model.fire(mc.Trigger.START)
    assert model.state == mc.State.PREFLIGHT and type(model.state) is str  # the machine holds plain strings
    with pytest.raises(MachineError):
        model.fire(mc.Trigger.HOMED)  # not a transition out of preflight
    model.fire(mc.Trigger.FAULT)
    assert model.entered == ["preflight", "fault"]
    assert {t.value for t, _, _ in mc.TRANSITIONS} == {t.value for t in mc.Trigger}


def test_an_old_logs_states_pass_the_enum_checks():
    """The fixture log (recorded before the states were an enum) audits without a state problem."""
    from cellrt.logs.audit import state_problems
    from cellrt.logs.joblog import read_log

    log = read_log(Path(__file__).parent / "fixtures" / "large-deformation-2026-12.mcap")
    assert log.transitions and state_problems(log) == []
    assert {t.dest for t in log.transitions} <= set(mc.STATES)
