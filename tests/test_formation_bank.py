"""A shard's laws as one array step (FormationBank) give what each node's own law gives."""

import copy

import control
import numpy as np
import pytest

from ground_station.analysis import formation_law
from ground_station.analysis.formation_law import FormationBank, FormationNode, errors
from tiltswarm.lti import diagonal_tf

s = control.tf("s")
#: first-order channels (the missions' SNI / SPR forms) and a second-order one
KS = {
    "first": [50 / (s + 50)] * 3 + [3 * (s + 2) / (s + 10)] * 3,
    "second": [40 / ((s + 5) * (s + 8))] + [50 / (s + 50)] * 5,
}
#: a discrete predictor per channel: z^-2 of a first-order lag
PRED = [((0.2,), (1.0, -0.8, 0.0, 0.0))] * 6


def _laws(form: str, k: str, n: int) -> list[FormationNode]:
    limit = [0.5, 0.5, 0.4, 0.2, 0.2, 0.3] if form != "printed" else None
    proto = FormationNode(
        1,
        diagonal_tf(KS[k]),
        0.02,
        form,
        limit,
        predictor=PRED if form == "predictor" else None,
    )
    laws = [copy.deepcopy(proto) for _ in range(n)]
    for i, law in enumerate(laws):
        law.agent = i + 1
    return laws


@pytest.mark.parametrize("k", sorted(KS))
@pytest.mark.parametrize("form", ["printed", "incremental", "setpoint", "predictor"])
def test_the_bank_steps_as_the_nodes_do(form, k):
    rng = np.random.default_rng(25)
    n = 7
    alone = _laws(form, k, n)
    banked = _laws(form, k, n)
    bank = FormationBank(banked)
    worst = 0.0
    for step in range(300):
        rows = np.flatnonzero(rng.random(n) < 0.8)  # a subset, as a realtime wake-up has
        if step % 37 == 5:
            r = int(rng.integers(n))
            alone[r].reset()
            bank.reset([r])
        Y = rng.normal(0, 2, (n, 6))
        E = rng.normal(0, 0.3, (n, 6))
        sigma = rng.uniform(0.2, 1.5, n)
        want = np.array([alone[i].setpoint_from_error(Y[i], E[i], sigma[i]) for i in rows]).reshape(
            len(rows), 6
        )
        got = bank.setpoints_from_errors(rows, Y[rows], E[rows], sigma[rows])
        if len(rows):
            worst = max(worst, float(np.max(np.abs(got - want))))
    assert worst < 1e-12
    if k == "first" and form != "predictor":
        assert worst == 0.0  # the same operations, in the same order: the same bits


def test_a_node_alone_and_its_bank_share_one_state():
    laws = _laws("incremental", "first", 3)
    bank = FormationBank(laws)
    bank.setpoints_from_errors([0, 1, 2], np.ones((3, 6)), np.ones((3, 6)), np.ones(3))
    assert np.all(laws[1].controller._x != 0)
    laws[1].reset()  # the node's reset clears its row of the bank
    assert np.all(bank.X[1] == 0) and np.all(bank.X[0] != 0)
    u = laws[0].setpoint_from_error(np.ones(6), np.ones(6), 1.0)  # the node steps its row
    twin = _laws("incremental", "first", 1)[0]
    for _ in range(2):
        ref = twin.setpoint_from_error(np.ones(6), np.ones(6), 1.0)
    assert np.array_equal(u, ref)


def test_a_bank_refuses_laws_that_differ():
    a = _laws("incremental", "first", 1)
    b = _laws("setpoint", "first", 1)
    with pytest.raises(ValueError, match="share"):
        FormationBank(a + b)


def test_the_errors_of_a_shard_in_one_step_are_the_nodes_to_the_bit(monkeypatch):
    """errors() against FormationNode.error, row by row: neighbours of every degree (none
    too), in each row's order, pinned or not, zeros and signs of zero included."""
    rng = np.random.default_rng(25)
    for _ in range(200):
        n = int(rng.integers(1, 9))
        ref = rng.normal(size=6).tolist()
        ys, hs, nbs, gs = [], [], [], []
        for _i in range(n):
            ys.append(rng.normal(size=6).tolist())
            hs.append((rng.normal(size=6) * rng.integers(0, 2)).tolist())
            deg = int(rng.integers(0, 5))
            nbs.append(
                {
                    int(j): (float(rng.uniform(0.2, 2.0)), rng.normal(size=6).tolist(), ys[-1])
                    for j in rng.permutation(20)[:deg]
                }
            )
            gs.append(float(rng.choice([0.0, 1.0, rng.uniform(0, 2)])))
        for array_rows in (1, 100):  # over arrays, and per row in floats
            monkeypatch.setattr(formation_law, "ERRORS_ARRAY_ROWS", array_rows)
            E = errors(ys, hs, nbs, gs, ref)
            for k in range(n):
                want = FormationNode.error(ys[k], hs[k], nbs[k], gs[k], ref)
                assert all(type(v) is float for v in E[k])
                assert np.array(E[k]).tobytes() == want.tobytes()
