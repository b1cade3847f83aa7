"""Every mission key is declared once (ground_station/mission_keys.py): the parser allows
exactly the table's keys, every key with a value of its own round-trips through the parser and
the writer, and docs/mission-file.md is the table."""

from __future__ import annotations

import copy

import pytest

from ground_station import mission_keys as mk
from ground_station.mission import (
    MissionError,
    default_mission_doc,
    mission_doc,
    parse_mission,
)


def _doc_with(name: str, example) -> dict:
    """The built-in mission's document with key ``name`` set to ``example`` (in the first
    entry of its array of tables, one made where the built-in mission has none)."""
    doc = copy.deepcopy(default_mission_doc())
    head, _, leaf = name.rpartition(".")
    if head == "":
        doc[leaf] = example
    elif head == "agents[]":  # a seventh agent, linked to the sixth, far from the others
        doc["agents"].append({"sysid": 7})
        doc["graph"]["edges"].append([6, 7, 1.0])
        for f in doc["formation"]:
            f["offsets"]["7"] = [9.0, 9.0, 0.0, 0.0, 0.0, 0.0]
        doc["agents"][-1][leaf] = example
    elif head.endswith("[]"):
        arr = head.removesuffix("[]")
        if arr == "uncertainty" and not doc.get(arr):
            doc[arr] = [{"num": [1.0], "den": [1.0, 1.0]}]
        doc[arr][0][leaf] = example
        if arr == "faults" and leaf == "kind" and example == "link":
            doc[arr][0]["duration_s"] = 1.0
    else:
        table = doc.setdefault(head, {})
        table[leaf] = example
        if head == "wind" and leaf in ("turbulence", "turbulence_m_s"):
            table.update(turbulence="dryden", turbulence_m_s=table.get("turbulence_m_s") or 0.5)
    return doc


def _holder(m, name: str):
    head = name.rpartition(".")[0]
    if head == "":
        return m
    if head.endswith("[]"):
        return getattr(m, head.removesuffix("[]"))[-1 if head == "agents[]" else 0]
    return m.wind if head == "wind" else m


def _plain(v):
    if isinstance(v, tuple) and v and all(isinstance(x, tuple) and len(x) == 2 for x in v):
        return dict(v)
    return list(v) if isinstance(v, tuple) else v


KEYED = [k for k in mk.KEYS if k.attr is not None and k.example is not None]


def test_every_key_with_an_attribute_has_an_example_unlike_its_default():
    assert [
        k.name for k in mk.KEYS if k.attr is not None and k.type != "tables" and k.example is None
    ] == []
    for k in KEYED:
        assert k.example != k.default, k.name


@pytest.mark.parametrize("k", KEYED, ids=[k.name for k in KEYED])
def test_a_key_round_trips(k):
    """Set in the file, the key reaches the mission; the writer writes it back; reading what
    was written gives the same mission."""
    m = parse_mission(_doc_with(k.name, k.example))
    assert _plain(getattr(_holder(m, k.name), k.attr)) == k.example
    written = mission_doc(m)
    again = parse_mission(written)
    assert again == m
    head, _, leaf = k.name.rpartition(".")
    where = written if head == "" else written[head.removesuffix("[]")]
    where = where[-1 if head == "agents[]" else 0] if head.endswith("[]") else where
    assert where[leaf] == k.example


def test_the_structural_keys_round_trip_too():
    """controller, graph, reference, formation, links: the built-in mission and one with
    every table read, written and read again give the same mission."""
    doc = default_mission_doc()
    doc["links"] = {"seed": 3, "mavlink": {"loss_pct": 5.0}, "zenoh": {"latency_ms": 20.0}}
    m = parse_mission(doc)
    w = mission_doc(m)
    assert parse_mission(w) == m
    assert set(w) <= mk.children("")  # every table the writer writes is declared
    for table in ("law", "health", "graph"):
        assert set(w[table]) <= mk.children(table)


@pytest.mark.parametrize(
    "table", ["", "law", "agents[]", "graph", "reference[]", "formation[]", "health", "faults[]"]
)
def test_each_table_allows_the_table_s_keys_and_names_them(table):
    doc = copy.deepcopy(default_mission_doc())
    if table == "":
        target = doc
    elif table.endswith("[]"):
        target = doc[table.removesuffix("[]")][0]
    else:
        target = doc.setdefault(table, {})
    target["no_such_key"] = 1
    with pytest.raises(MissionError) as err:
        parse_mission(doc)
    text = str(err.value)
    assert "unknown key 'no_such_key'" in text
    assert ", ".join(sorted(mk.children(table))) in text


def test_wind_and_uncertainty_allow_the_table_s_keys():
    for table, extra in (("wind", {}), ("uncertainty[]", {"num": [1.0], "den": [1.0, 1.0]})):
        doc = copy.deepcopy(default_mission_doc())
        entry = {**extra, "no_such_key": 1}
        doc[table.removesuffix("[]")] = [entry] if table.endswith("[]") else entry
        with pytest.raises(MissionError) as err:
            parse_mission(doc)
        assert ", ".join(sorted(mk.children(table))) in str(err.value)


def test_a_value_out_of_the_table_s_range_is_named_with_the_range():
    doc = _doc_with("health.heartbeat_rate_hz", 80.0)
    with pytest.raises(MissionError, match=r"health.heartbeat_rate_hz: 0.2..50 Hz, got 80"):
        parse_mission(doc)
    doc = _doc_with("wind.gust_m_s", 99.0)
    lo, hi, unit = mk.param_range(mk.key("wind.gust_m_s"))
    with pytest.raises(MissionError, match=rf"wind.gust_m_s: {lo:g}..{hi:g} {unit}"):
        parse_mission(doc)


def test_the_docs_page_is_the_table():
    from pathlib import Path

    page = Path(__file__).resolve().parents[1] / mk.DOC_FILE
    assert page.read_text() == mk.markdown(), (
        f"{mk.DOC_FILE} is stale: python3 -c 'import ground_station.mission_keys as k; "
        "k.write_markdown()'"
    )
    for k in mk.KEYS:
        assert f"| `{k.name}` |" in page.read_text()
