"""Smoke test of ``bench/reliability.py``: one kill, one link cut and one killed zenoh node,
on real processes, each declared lost by the real supervisor within sane bounds."""

import pytest

from bench import reliability as rel

pytestmark = pytest.mark.slow


def test_one_of_each_is_detected(tmp_path):
    m = rel.heartbeat_runs(10.0, kills=1, silent=1, tmp=tmp_path, seed=0)
    w = m["window_s"]
    assert w == pytest.approx(0.3)
    assert m["kill"]["n"] == 1 and m["silent_link"]["n"] == 1
    assert w - 0.15 < m["kill"]["max_s"] < w + 0.5
    # the rule: nothing heard for more than the window, measured from the last message in
    assert w <= m["silent_link"]["max_s"] < w + 0.5
    lv = rel.liveliness_runs(kills=1, frozen=0, seed=0)
    assert lv["kill"]["n"] == 1 and "frozen" not in lv
    assert 0.0 < lv["delete_arrival"]["max_s"] <= lv["kill"]["max_s"] < 1.0
