"""The link impairment model on its own: statistics, determinism, ordering, windows, errors."""

import math
from dataclasses import replace
from itertools import pairwise

import pytest

from ground_station.mission import MissionError, default_mission_doc, parse_mission
from tiltswarm.impair import (
    Burst,
    ImpairedLink,
    LinkPlan,
    LinkSpec,
    LinkSpecError,
    Partition,
)

DT = 0.02


def _run(link: ImpairedLink, n: int, window=None) -> list[tuple[float, int]]:
    """Offer messages 0..n-1 every DT; returns (delivery time, message) pairs."""
    out = []
    for i in range(n):
        t = i * DT
        out += [(t, m) for m in link.offer(i, t, t if window is None else window(t))]
    t = n * DT
    while link.queued:
        t += DT
        out += [(t, m) for m in link.due(t)]
    return out


def test_random_loss_rate_and_seeded_determinism():
    spec = LinkSpec(loss_pct=20.0)
    a = _run(ImpairedLink("mavlink/1/down", spec, seed=3), 20_000)
    b = _run(ImpairedLink("mavlink/1/down", spec, seed=3), 20_000)
    c = _run(ImpairedLink("mavlink/1/down", spec, seed=4), 20_000)
    other_link = _run(ImpairedLink("mavlink/2/down", spec, seed=3), 20_000)
    assert a == b  # same seed, same link, same traffic: same fate for every message
    assert a != c and a != other_link
    lost = 1.0 - len(a) / 20_000
    assert lost == pytest.approx(0.20, abs=0.01)


def test_gilbert_elliott_burst_lengths():
    link = ImpairedLink("x", LinkSpec(burst=Burst(2.0, 25.0)), seed=1)
    got = {m for _, m in _run(link, 50_000)}
    runs, cur = [], 0
    for i in range(50_000):
        if i not in got:
            cur += 1
        elif cur:
            runs.append(cur)
            cur = 0
    mean_burst = sum(runs) / len(runs)
    assert mean_burst == pytest.approx(1 / 0.25, rel=0.1)  # 100 / p_exit_pct messages
    # stationary share of the bad state: p / (p + r)
    assert 1 - len(got) / 50_000 == pytest.approx(2.0 / 27.0, rel=0.15)
    assert link.stats.lost_burst == 50_000 - len(got)


def test_latency_with_jitter_keeps_order_unless_reordering():
    spec = LinkSpec(latency_ms=200.0, jitter_ms=50.0)
    out = _run(ImpairedLink("z", spec, seed=2), 2000)
    assert [m for _, m in out] == list(range(2000))  # a queue: nobody overtakes
    delays = [t - m * DT for t, m in out]
    assert min(delays) >= 0.15 - 1e-9 and max(delays) <= 0.25 + DT + 1e-9
    assert sum(delays) / len(delays) == pytest.approx(0.2 + DT / 2, abs=0.02)

    out = _run(ImpairedLink("z", replace(spec, reorder_pct=10.0, reorder_ms=100.0), seed=2), 2000)
    order = [m for _, m in out]
    assert sorted(order) == list(range(2000))  # nothing lost
    overtaken = sum(1 for x, y in pairwise(order) if y < x)
    assert 100 < overtaken < 300


def test_blackout_and_partition_windows():
    spec = LinkSpec(blackouts=((2.0, 3.0),))
    link = ImpairedLink("b", spec)
    got = [m for _, m in _run(link, 500)]  # 0 .. 10 s
    assert all(not 2.0 <= m * DT < 5.0 for m in got)
    assert len(got) == 500 - 150 and link.stats.lost_blackout == 150

    p = Partition(1.0, 2.0, (frozenset({1, 2, 3}), frozenset({4, 5, 6})))
    assert p.separates(1, 4, 1.5) and not p.separates(1, 2, 1.5) and not p.separates(1, 4, 3.0)
    across = ImpairedLink("zenoh/4->1", LinkSpec(), partitions=(p,), ends=(4, 1))
    assert len(_run(across, 200)) == 200 - 100  # 1 s .. 3 s at 50 Hz
    assert across.stats.lost_partition == 100


def test_delivered_now_without_latency():
    link = ImpairedLink("n", LinkSpec(loss_pct=50.0), seed=0)
    for i in range(100):
        out = link.offer(i, i * DT)
        assert out in ([], [i])
    assert link.queued == 0 and link.stats.delay_max_s == 0.0


def test_command_line_and_mission_forms():
    s = LinkSpec.parse("loss=20,latency=200,jitter=50,burst=2:30,reorder=5,blackout=22+3")
    assert s.loss_pct == 20 and s.burst == Burst(2, 30) and s.blackouts == ((22.0, 3.0),)
    assert s.describe().startswith("20 % loss")
    doc = default_mission_doc()
    doc["links"] = {
        "seed": 7,
        "mavlink": {"loss_pct": 10.0},
        "zenoh": {"latency_ms": 40.0, "jitter_ms": 10.0},
        "agent": {"2": {"blackouts": [[22.0, 3.0]]}},
        "partition": [{"t": 20.0, "duration_s": 5.0, "groups": [[1, 2, 3], [4, 5, 6]]}],
    }
    m = parse_mission(doc)
    plan = m.links
    assert plan.seed == 7 and plan.active
    assert plan.mavlink_for(2).loss_pct == 10.0 and plan.mavlink_for(2).blackouts  # layered
    assert plan.mavlink_for(3).blackouts == ()
    assert plan.zenoh_link(4, 1).ends == (4, 1)
    assert plan.loop_delay_s(m.sysids) == pytest.approx(0.05)
    cli = plan.with_cli(["all:loss=5", "3:latency=100"], m.sysids)
    assert cli.zenoh.loss_pct == 5 and cli.mavlink_for(3).latency_ms == 100
    assert cli.partitions == plan.partitions
    assert not LinkPlan().active


@pytest.mark.parametrize(
    "links, needle",
    [
        ({"mavlink": {"loss_pct": 120}}, "links.mavlink.loss_pct"),
        ({"mavlink": {"loss": 20}}, "unknown key 'loss'"),
        ({"zenoh": {"latency_ms": 10, "jitter_ms": 20}}, "jitter_ms"),
        ({"agent": {"9": {"loss_pct": 1}}}, "agent 9 is not in the mission"),
        ({"mavlink": {"burst": {"p_enter_pct": 1, "p_exit_pct": 0}}}, "p_exit_pct"),
        ({"mavlink": {"blackouts": [[1.0]]}}, "blackouts[0]"),
        ({"partition": [{"t": 1, "duration_s": 1, "groups": [[1, 2], [2, 3]]}]}, "agent 2 twice"),
        ({"partition": [{"t": 1, "duration_s": 1, "groups": [[1], [42]]}]}, "42 not in the"),
        ({"seed": "x"}, "links.seed"),
        ({"mavlink": {"latency_ms": math.nan}}, "latency_ms"),
    ],
)
def test_bad_links_are_named(links, needle):
    doc = default_mission_doc()
    doc["links"] = links
    with pytest.raises(MissionError) as exc:
        parse_mission(doc)
    assert needle in str(exc.value)


@pytest.mark.parametrize(
    "item, needle",
    [
        ("all", "WHICH:SPEC"),
        ("all:loss", "not KEY=VALUE"),
        ("all:speed=3", "unknown key 'speed'"),
        ("sky:loss=3", "WHICH must be"),
        ("all:burst=1", "P_ENTER:P_EXIT"),
        ("all:blackout=3", "T+DURATION"),
    ],
)
def test_bad_cli_links_are_named(item, needle):
    with pytest.raises(LinkSpecError) as exc:
        LinkPlan().with_cli([item], [1, 2])
    assert needle in str(exc.value)
