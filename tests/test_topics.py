"""The topic catalogue (railsim.topics) against docs/log-format.md and against what the
simulator and the self-tuning controller actually write."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from railsim import topics as T
from railsim.controllers import make_controller
from railsim.params import RunSettings
from railsim.simulate import simulate

DOC = Path(__file__).resolve().parents[1] / "docs" / "log-format.md"


def doc_topic_table() -> dict[str, tuple[list[str], list[str]]]:
    """topic -> (fields, units) of the table under "## Topics and fields"."""
    text = DOC.read_text()
    section = text[text.index("## Topics and fields") :]
    rows = {}
    for line in section.splitlines():
        if not line.startswith("| `/"):
            if rows and not line.startswith("|"):
                break
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        topic = cells[0].strip("`")
        fields = re.findall(r"`([^`]+)`", cells[1])
        units = [u.strip() for u in cells[2].split(",")]
        rows[topic] = (fields, units)
    return rows


def catalogue() -> dict[str, tuple[str, ...]]:
    """topic -> fields, written as the doc writes them (``W`` for either wheelset)."""
    out = {spec.topic("W"): spec.fields for spec in (*T.WHEELSET_TOPICS, T.ESTIMATE)}
    out |= {spec.topic(T.BODY): spec.fields for spec in T.BODY_TOPICS}
    return out


def doc_unit(unit: str) -> str:
    return unit.replace("·", "*").replace("²", "^2").split(" ")[0]


def test_the_log_format_doc_lists_every_catalogue_topic_with_its_fields_and_units():
    doc = doc_topic_table()
    expected = catalogue()
    assert set(doc) == set(expected) | {T.GAIN_TOPIC}
    for topic, fields in expected.items():
        doc_fields, doc_units = doc[topic]
        assert tuple(doc_fields) == fields, topic
        assert [doc_unit(u) for u in doc_units] == [T.unit_of(f) for f in fields], topic
    gain_fields, _ = doc[T.GAIN_TOPIC]
    assert tuple(gain_fields[:2]) == T.gain_fields(1, 2)


def test_the_doc_unit_suffix_table_is_the_catalogue_suffix_table():
    text = DOC.read_text()
    pairs = dict(re.findall(r"`(_\w+)` \| ([^|`]+?) \|", text))
    assert {k: doc_unit(v) for k, v in pairs.items()} == dict(T.UNIT_SUFFIXES)


@pytest.mark.parametrize(
    ("model", "track", "faults"), [(1, "straight", ()), (2, "curved", ("saturation",))]
)
def test_the_simulator_writes_the_catalogue_topics(model, track, faults):
    """A recording sink that keeps the declared topics: every one is in the catalogue, with the
    catalogue's fields, and every catalogue topic that applies is declared."""
    from railsim import faults as F

    declared: dict[str, tuple[str, ...]] = {}

    class Sink:
        def add_topic(self, topic, fields):
            declared[topic] = tuple(fields)

        def write(self, topic, t_ns, columns):
            assert tuple(columns) == declared[topic]

        def write_event(self, t_ns, kind, **fields):
            pass

    fault_list = (F.TorqueSaturation("torque", 1e9, 0.0, 0.5),) if faults else ()
    settings = RunSettings(model=model, track=track, duration_s=1.0, faults=fault_list)
    simulate(settings, make_controller("self-tuning", estimator="lae-vff"), sink=Sink())
    wheelsets = T.WHEELSETS[: 1 if model == 1 else 2]
    expected = {spec.topic(ws): spec.fields for ws in wheelsets for spec in T.WHEELSET_TOPICS}
    expected |= {T.ESTIMATE.topic(ws): T.ESTIMATE_FIELDS for ws in wheelsets}
    if track != "curved":
        expected = {k: v for k, v in expected.items() if not k.endswith("/curve")}
    if not faults:
        expected = {k: v for k, v in expected.items() if not k.endswith("/torque_command")}
    if model == 2:
        expected |= {spec.topic(T.BODY): spec.fields for spec in T.BODY_TOPICS}
    gain = declared.pop(T.GAIN_TOPIC)
    n_s = 4 if model == 1 else 12
    assert gain == T.gain_fields(len(wheelsets), n_s)
    assert declared == expected


def test_signal_keys_point_at_catalogue_fields():
    for spec, field in [*T.WHEELSET_SIGNALS.values(), *T.BODY_SIGNALS.values()]:
        assert field in spec.fields
    assert set(T.SENSOR_SIGNALS) <= set(T.WHEELSET_SIGNALS)
    assert set(T.REQUIRED_SIGNALS) <= set(T.WHEELSET_SIGNALS)
    assert tuple(T.WHEELSET_SIGNALS[s][1] for s in T.TRUTH_SIGNALS) == T.TRUTH_FIELDS
    assert tuple(T.BODY_SIGNALS[s][1] for s in T.STATE_SIGNALS) == T.STATE_FIELDS
