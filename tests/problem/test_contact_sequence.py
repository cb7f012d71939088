"""ContactSequence: the stage sets and targets at given times, and bad sequences."""

import numpy as np
import pytest

from idmpc.problem.contact_sequence import ContactSequence, Phase

FEET = ("A", "B", "C")
PA, PB, PC = np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])
PB2 = np.array([0, 2.0, 0])


def sequence():
    # A stands throughout; B swings over [0.2, 0.4); C stands until 0.3
    return ContactSequence(FEET, [
        Phase(0.0, 0.2, ["A", "B", "C"], {"A": PA, "B": PB, "C": PC}),
        Phase(0.2, 0.3, ["A", "C"]),
        Phase(0.3, 0.4, ["A"]),
        Phase(0.4, 0.6, ["A", "B"], {"B": PB2}),
    ])


def test_switch_inside_the_horizon_and_at_a_node():
    seq = sequence()
    t = np.array([0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45])  # 0.2, 0.3, 0.4: exactly at switches
    active, P = seq.sets_at(t)
    expected = np.array([[1, 1, 1], [1, 1, 1], [1, 0, 1], [1, 0, 1], [1, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 0]],
                        dtype=bool)
    np.testing.assert_array_equal(active, expected)
    # a stage exactly at a switch takes the phase starting there ([start, end) phases)
    assert not active[2, 1] and active[1, 1]
    # stance targets: the stance's foothold; A's one foothold holds over its whole stance
    np.testing.assert_array_equal(P[:, 0], np.tile(PA, (8, 1)))
    np.testing.assert_array_equal(P[:2, 1], [PB, PB])
    np.testing.assert_array_equal(P[6:, 1], [PB2, PB2])
    # an inactive contact's target is its next stance's foothold (B during its swing), else its previous (C)
    np.testing.assert_array_equal(P[2:6, 1], np.tile(PB2, (4, 1)))
    np.testing.assert_array_equal(P[4:, 2], np.tile(PC, (4, 1)))


def test_beyond_the_ends_the_first_and_last_phases_hold():
    seq = sequence()
    active, P = seq.sets_at([-1.0, 0.6, 5.0])
    np.testing.assert_array_equal(active, [[1, 1, 1], [1, 1, 0], [1, 1, 0]])
    np.testing.assert_array_equal(P[2, 1], PB2)


def test_set_foothold_moves_the_whole_stance():
    seq = sequence()
    seq.set_foothold("A", 0.45, [5.0, 5.0, 0.0])
    _, P = seq.sets_at([0.0, 0.25, 0.5])
    np.testing.assert_array_equal(P[:, 0], np.tile([5.0, 5.0, 0.0], (3, 1)))
    with pytest.raises(ValueError, match="'B' is not in stance at t = 0.25"):
        seq.set_foothold("B", 0.25, [0, 0, 0])
    assert seq.stance_bounds("B", 0.25) == (0.2, 0.4)
    assert seq.stance_bounds("A", 0.25) == (0.0, 0.6)


def test_stance_without_a_foothold():
    seq = ContactSequence(FEET, [Phase(0.0, 1.0, ["A"])])
    with pytest.raises(ValueError, match="'A' is in stance at t = 0.5 without a foothold"):
        seq.sets_at([0.5])


@pytest.mark.parametrize("phases, message", [
    ([], "at least one phase"),
    ([Phase(0.0, 0.5, ["A"]), Phase(0.4, 1.0, ["B"])], r"phases 0 and 1 overlap: \[0, 0.5\) and \[0.4, 1\)"),
    ([Phase(0.5, 1.0, ["A"]), Phase(0.0, 0.4, ["B"])], "not sorted by start time: phase 1 starts at 0"),
    ([Phase(0.0, 0.5, ["A", "D"])], "phase 0: unknown contact 'D'"),
    ([Phase(float("nan"), 0.5, ["A"])], "phase 0: start must be a finite number, got nan"),
    ([Phase(0.0, float("inf"), ["A"])], "phase 0: end must be a finite number, got inf"),
    ([Phase(0.5, 0.5, ["A"])], "phase 0: end 0.5 is not after start 0.5"),
    ([Phase(0.0, 0.5, ["A"], {"B": PB})], "a foothold for 'B', which is not active"),
    ([Phase(0.0, 0.5, ["A"], {"A": [0.0, np.nan, 0.0]})], "foothold of 'A' must be a finite 3-vector"),
    ([Phase(0.0, 0.5, ["A"], {"A": PA}), Phase(0.5, 1.0, ["A"], {"A": PB})],
     "phases 0 and 1 of one stance give different footholds"),
])
def test_bad_sequences(phases, message):
    with pytest.raises(ValueError, match=message):
        ContactSequence(FEET, phases)


def test_bad_contacts_and_times():
    with pytest.raises(ValueError, match="duplicate contact names"):
        ContactSequence(("A", "A"), [Phase(0, 1, ["A"])])
    with pytest.raises(TypeError, match="got the string 'AB'"):
        Phase(0, 1, "AB")
    with pytest.raises(ValueError, match="times contain NaN"):
        sequence().sets_at([0.1, np.nan])
    with pytest.raises(ValueError, match="unknown contact 'Z'"):
        sequence().set_foothold("Z", 0.1, PA)


def test_inactive_targets_and_phase_indices_against_a_plain_scan(rng):
    """A random sequence with unknown footholds: each inactive contact's target is the foothold of the first
    stance after it if known, else of the last one before it if known, else NaN; each time's phase the last
    one starting at or before it (the first before all); both by a scan of the phases written here."""
    names = ("A", "B", "C", "D")
    K = 40
    mask = rng.random((K, len(names))) < 0.6
    mask[:, 0] = True  # never no contact at all
    phases = []
    for k in range(K):
        active = [n for n, m in zip(names, mask[k]) if m]
        holds = {n: rng.standard_normal(3) for n in active
                 if (k == 0 or not mask[k - 1, names.index(n)]) and rng.random() < 0.7}  # a stance's first phase
        phases.append(Phase(0.1 * k, 0.1 * (k + 1), active, holds))
    seq = ContactSequence(names, phases)
    got = seq.filled_footholds()
    F = seq.footholds
    for k in range(K):
        for c in range(len(names)):
            if mask[k, c]:
                want = F[k, c]
            else:
                after = next((j for j in range(k + 1, K) if mask[j, c]), None)
                before = next((j for j in range(k - 1, -1, -1) if mask[j, c]), None)
                want = np.full(3, np.nan)
                if after is not None and np.isfinite(F[after, c]).all():
                    want = F[after, c]
                elif before is not None and np.isfinite(F[before, c]).all():
                    want = F[before, c]
            np.testing.assert_array_equal(got[k, c], want)
    t = np.concatenate([[-1.0, 0.0, 4.0, 7.5], 4.2 * rng.random(50)])
    want = [max([k for k in range(K) if 0.1 * k <= x] or [0]) for x in t]
    np.testing.assert_array_equal(seq.phase_index(t), want)
    np.testing.assert_array_equal(seq.phase_index(t.reshape(2, -1)), np.reshape(want, (2, -1)))
    with pytest.raises(ValueError, match="times contain NaN or inf"):
        seq.phase_index([0.1, np.nan])


def test_written_footholds_reach_the_filled_targets():
    """write_footholds (a planner's writes) replaces the kept filled footholds: the next query sees them."""
    seq = ContactSequence(("A", "B"), [Phase(0.0, 0.5, ["A", "B"], {"A": [0, 0, 0], "B": [1, 0, 0]}),
                                      Phase(0.5, 1.0, ["A"]), Phase(1.0, 1.5, ["A", "B"], {"B": [2, 0, 0]})])
    np.testing.assert_array_equal(seq.filled_footholds()[1, 1], [2, 0, 0])  # B's next stance's foothold
    seq.write_footholds(seq.stances(1)[1], 1, [3.0, 0.5, 0.0])
    np.testing.assert_array_equal(seq.filled_footholds()[1, 1], [3.0, 0.5, 0.0])
    active, targets = seq.sets_at([0.7, 1.2])
    np.testing.assert_array_equal(targets[:, 1], [[3.0, 0.5, 0.0]] * 2)
    seq.write_footholds(np.array([0]), np.array([0]), np.array([[0.1, 0.2, 0.0]]))
    np.testing.assert_array_equal(seq.sets_at([0.2])[1][0, 0], [0.1, 0.2, 0.0])
