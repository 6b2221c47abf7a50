"""Tests for asmq.theory: the enumerators, the key functions, the formulas and the report."""

import dataclasses
import itertools
from collections import Counter
from fractions import Fraction
from math import comb

import pytest

from asmq import theory
from asmq.symbols import MARKER, B, E, F, P, R
from asmq.symbols import L as L_

# ------------------------------------------------------------------ key functions


@pytest.mark.parametrize(
    "history, energy, vertical",
    [
        ([], 0, 0),
        ([F, F, B, B, B], 5, 0),
        ([F, E, F, F], 2, 2),
        ([F, F, E], 0, 0),
        ([B, F], 2, 1),  # b at the base does not move
        ([F, P, L_, R, F, B], 6, 1),
        ([F, F, MARKER, F], 3, 1),  # marker clears the position, is not an action
    ],
)
def test_keys_on_hand_checked_histories(history, energy, vertical):
    assert theory.energy_key(history) == energy
    assert theory.vertical_key(history) == vertical


def test_suffix_f_count_counts_only_after_last_e():
    assert theory.suffix_f_count([F, F, E, F, B, F]) == 2
    assert theory.suffix_f_count([F, F, F]) == 3
    assert theory.suffix_f_count([F, E]) == 0


# ------------------------------------------------------------- DP vs brute force


@pytest.mark.parametrize("actions", [theory.ALL_ACTIONS, theory.ONE_D_ACTIONS])
def test_energy_dp_matches_brute_force(actions):
    max_length = 5
    dp = theory.energy_counts(max_length, actions)
    for length in range(max_length + 1):
        brute = Counter(theory.energy_key(h) for h in theory.brute_force_histories(length, actions))
        assert [dp[length][k] for k in range(length + 1)] == [brute[k] for k in range(length + 1)]
        assert sum(dp[length]) == sum(len(actions) ** n for n in range(length + 1))


def test_suffix_dp_matches_brute_force():
    max_length, max_f = 5, 5
    dp = theory.suffix_counts(max_length, max_f)
    for length in range(max_length + 1):
        brute = Counter(
            (theory.suffix_f_count(h), theory.vertical_key(h))
            for h in theory.brute_force_histories(length)
        )
        assert dp[length] == dict(brute)


def test_moving_fb_count_matches_brute_force_and_ballot_numbers():
    for c in range(6):
        for d in range(c + 1):
            backs = c - d
            brute = 0
            for positions in itertools.combinations(range(c + backs), backs):
                seq = [B if i in positions else F for i in range(c + backs)]
                key, ok = 0, True
                for a in seq:
                    if a == B and key == 0:
                        ok = False
                    key += 1 if a == F else -1
                brute += ok and key == d
            assert theory.moving_fb_count(c, d) == brute
            assert brute == comb(c + backs, backs) - (comb(c + backs, backs - 1) if backs else 0)
    # The paper's example: C - d = 2 with d = 0 gives [f,f,b,b] and [f,b,f,b] only.
    assert theory.moving_fb_count(2, 0) == 2


# -------------------------------------------------------------------- formulas


def test_theorem3_coefficients():
    a = theory.theorem3_coefficients()
    assert len(a) == 13
    # The paper says a_6 = 3, but the product has four z^6 terms:
    # z^4*z^2, z^2*z^4, z^3*z^3 (via z^3+1) and z*z^2*z^3.
    assert (a[0], a[6], a[12]) == (1, 4, 1)
    assert theory.PAPER_STATED_COEFFICIENTS == {0: 1, 6: 3, 12: 1}
    assert a[6] != theory.PAPER_STATED_COEFFICIENTS[6]
    # Eq. (10) is right: this numerator over (1-z^6)^3 is 1/((1-z)(1-z^2)(1-z^3)).
    assert a == theory.poly_mul(theory.poly_mul([1] * 6, [1, 0, 1, 0, 1]), [1, 0, 0, 1])
    assert sum(a) == 6 * 3 * 2
    assert a == a[::-1]


def test_theorem3_bound_is_partitions_into_1_2_3():
    for m in range(30):
        assert theory.theorem3_bound(m, 0) == theory.partitions_into_1_2_3(m)
        assert theory.theorem3_bound(m + 4, 4) == theory.partitions_into_1_2_3(m)
    assert [theory.partitions_into_1_2_3(m) for m in range(8)] == [1, 1, 2, 3, 4, 5, 7, 8]
    assert theory.theorem3_bound(1, 2) == 0


def test_theorem2_formula_is_exact_and_matches_paper_values():
    assert theory.theorem2_formula(3, 2) == 9 + 6
    assert theory.theorem2_formula(1, 0) == Fraction(5, 3)  # not even an integer at l = 0


def test_theorem2_printed_formula_holds_in_1d_exactly_on_the_diagonal():
    rows = [r for r in theory.check_theorem2(10) if r.model == theory.MODEL_2_ONE_D]
    assert {(r.param("L"), r.param("l")) for r in rows if r.holds} == {(n, n) for n in range(11)}


def test_theorem2_proof_sum_and_corrected_form_match_enumeration():
    rows = theory.check_theorem2(9)
    for model in (theory.MODEL_2_PROOF_SUM, theory.MODEL_2_CORRECTED):
        mine = [r for r in rows if r.model == model]
        assert len(mine) == 55 and all(r.holds for r in mine)
    full = [r for r in rows if r.model == theory.MODEL_2_FULL]
    assert [(r.param("L"), r.param("l")) for r in full if r.holds] == [(0, 0)]


def test_theorem3_rows():
    rows = theory.check_theorem3(6, 6)
    fb = [r for r in rows if r.model == theory.MODEL_3_FB]
    assert len(fb) == 28 and all(r.holds for r in fb)
    full = [r for r in rows if r.model != theory.MODEL_3_FB]
    for r in full:
        c, d = r.param("C"), r.param("d")
        assert r.holds == (2 * c - d <= 6)  # fails exactly where the length bound is too short
    assert all(r.formula == theory.theorem3_bound(r.param("C"), r.param("d")) for r in rows)
    assert len(theory.check_theorem3(3)) == 10  # without a length bound only the f,b model


# ---------------------------------------------------------------------- report


def test_report_has_verdict_lines_for_both_theorems():
    report = theory.main(4)
    lines = report.splitlines()
    t2 = [ln for ln in lines if ln.startswith("Theorem 2 [")]
    t3 = [ln for ln in lines if ln.startswith("Theorem 3 [")]
    assert len(t2) == 4 and len(t3) == 3
    assert (
        "Theorem 3 [Equation (4)]: computed a_0=1, a_6=4, a_12=1; paper states a_0=1, a_6=3, a_12=1; differs at a_6"
        in report
    )
    assert (
        "Theorem 2 [6 actions, paper formula]: formula matches 1 of 15 (L, l) cases; first mismatch L=1, l=0"
        in report
    )
    assert (
        "Theorem 3 [f,b only, every b moves]: bound holds in 15 of 15 (C, d) cases; no mismatch"
        in report
    )
    assert "ok" in report and "NO" in report


def test_row_is_frozen():
    row = theory.check_theorem2(0)[0]
    with pytest.raises(dataclasses.FrozenInstanceError):
        row.holds = False


# ------------------------------------------------------------------- arguments


@pytest.mark.parametrize("bad", [-1, 17, 2.0, "3", True])
def test_bad_lengths_raise(bad):
    with pytest.raises(ValueError):
        theory.check_theorem2(bad)
    with pytest.raises(ValueError):
        theory.check_theorem3(bad)
    with pytest.raises(ValueError):
        theory.main(bad)


def test_bad_max_length_for_theorem3_and_brute_force_limit():
    with pytest.raises(ValueError, match="max_length"):
        theory.check_theorem3(2, -1)
    with pytest.raises(ValueError, match="<= 8"):
        list(theory.brute_force_histories(9))
