"""Check the paper's closed forms for the size of similar sets (Theorems 2 and 3).

The paper (Entropy 2021, 23, 737, section 4) states two closed forms for the
"theoretical maximum size" of the similar sets used by Algorithm 4, i.e. the
number of distinct history states that share a state key:

* Theorem 2: among states of length <= L whose energy key is l, there are
  3^(L-1) + 2 * 3^(l-1) of them.
* Theorem 3: among states whose suffix after the last e holds exactly C f's and
  whose advance distance (vertical key) is d, there are at least
  sum over 6k + n = C - d of a_n * binom(k + 2, 2), with a_n the coefficients
  of (z^5+z^4+z^3+z^2+z+1)(z^4+z^2+1)(z^3+1).

Both formulas are taken from the paper as printed. This module counts the
states by enumeration (dynamic programming over state-key counts, checked
against a literal itertools.product enumerator in the tests) and reports, case
by case, where each formula holds and where it does not, under a few natural
readings of the paper (the full 6-action alphabet, and the 1-D world with
actions f, b, p, e that the proof's intermediate sum "1 + 1 + 4 + ..." implies).

Actions follow docs/spec.md: f=0, b=1, l=2, r=3, p=4, e=5; the task marker 6 is not
an action. The key functions honour the marker as SPEC section 4 says, but the
counts here are over single-task histories (no markers).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from math import comb

from asmq.symbols import B, E, F, P, R
from asmq.symbols import L as L_
from asmq.tree import history_keys

ALL_ACTIONS: tuple[int, ...] = (F, B, L_, R, P, E)
ONE_D_ACTIONS: tuple[int, ...] = (F, B, P, E)  # theta = 0: l and r never help

MAX_LENGTH = 16  # 6^16 histories: beyond this the brute-force comparisons are meaningless
MAX_BRUTE_FORCE_LENGTH = 8  # literal enumeration is 6^L; keep it for small cases only

MODEL_2_FULL = "6 actions, paper formula"
MODEL_2_ONE_D = "1-D f,b,p,e, paper formula"
MODEL_2_PROOF_SUM = "1-D f,b,p,e, proof's sum"
MODEL_2_CORRECTED = "6 actions, corrected form"
MODEL_3_FB = "f,b only, every b moves"
MODEL_3_FULL = "6 actions, length <= L"


@dataclass(frozen=True)
class Row:
    """One compared case: which theorem and model, its parameters, both numbers."""

    theorem: int
    model: str
    params: tuple[tuple[str, int], ...]
    enumerated: int
    formula: Fraction
    holds: bool

    def param(self, name: str) -> int:
        """Value of one parameter by name (e.g. "L", "l", "C", "d")."""
        return dict(self.params)[name]


# --------------------------------------------------------------------------- keys


def energy_key(history: Iterable[int]) -> int:
    """Actions since the last e (markers do not count); the whole length if no e."""
    return history_keys(history)[0]


def vertical_key(history: Iterable[int]) -> int:
    """Advance distance: +1 on f, -1 on b unless at the base, reset on e and on a marker."""
    return history_keys(history)[1]


def suffix_f_count(history: Sequence[int]) -> int:
    """Number of f's after the last e (the paper's Cou(sub(s, |P(s, e)|max, end), f))."""
    count = 0
    for symbol in history:
        if symbol == E:
            count = 0
        elif symbol == F:
            count += 1
    return count


# ------------------------------------------------------------------ validation


def _check_length(name: str, value: int, limit: int = MAX_LENGTH) -> None:
    """Reject anything but an int in 0..limit, so callers get a clear message."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an int, got {value!r}")
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
    if value > limit:
        raise ValueError(f"{name} must be <= {limit}, got {value}")


# ---------------------------------------------------------------- enumeration


def brute_force_histories(
    max_length: int, actions: Sequence[int] = ALL_ACTIONS
) -> Iterator[tuple[int, ...]]:
    """Every history of length 0..max_length, literally; only for checking the DP."""
    _check_length("max_length", max_length, MAX_BRUTE_FORCE_LENGTH)
    for length in range(max_length + 1):
        yield from itertools.product(actions, repeat=length)


def energy_counts(max_length: int, actions: Sequence[int] = ALL_ACTIONS) -> list[list[int]]:
    """counts[L][l]: histories of length <= L with energy key l, by DP over (length, key).

    Appending e sends any key to 0; appending any other action adds 1.
    """
    _check_length("max_length", max_length)
    non_e = sum(1 for a in actions if a != E)
    has_e = E in actions
    exact = [1] + [0] * max_length  # histories of the current length, by energy key
    cumulative = [list(exact)]
    for _ in range(max_length):
        nxt = [0] * (max_length + 1)
        nxt[0] = sum(exact) if has_e else 0
        for key in range(max_length):
            nxt[key + 1] += exact[key] * non_e
        exact = nxt
        cumulative.append([c + x for c, x in zip(cumulative[-1], exact)])
    return cumulative


def suffix_counts(
    max_length: int, max_f: int, actions: Sequence[int] = ALL_ACTIONS
) -> list[dict[tuple[int, int], int]]:
    """counts[L][(C, d)]: histories of length <= L with C f's after the last e and vertical key d.

    DP over (suffix f count, vertical key): e resets both, f adds one to both,
    b lowers the key unless it is 0, l, r and p change neither.
    """
    _check_length("max_length", max_length)
    _check_length("max_f", max_f)
    exact: dict[tuple[int, int], int] = {(0, 0): 1}
    cumulative = [dict(exact)]
    for _ in range(max_length):
        nxt: dict[tuple[int, int], int] = {}
        for (c, d), n in exact.items():
            for a in actions:
                if a == E:
                    key = (0, 0)
                elif a == F:
                    key = (c + 1, d + 1)
                elif a == B:
                    key = (c, max(0, d - 1))
                else:
                    key = (c, d)
                if key[0] <= max_f:
                    nxt[key] = nxt.get(key, 0) + n
        exact = nxt
        total = dict(cumulative[-1])
        for key, n in exact.items():
            total[key] = total.get(key, 0) + n
        cumulative.append(total)
    return cumulative


def moving_fb_count(c: int, d: int) -> int:
    """Orderings of C f's and C-d b's in which every b moves (never a b at the base).

    This is the set the paper's proof counts: [f,f,b,b] and [f,b,f,b] qualify,
    [b,b,f,f] does not. DP over the vertical key; the answer is a ballot number.
    """
    if d < 0 or d > c:
        return 0
    backs = c - d
    # ways[j][v]: sequences with some f's, j b's, ending at key v; step by length.
    ways = {(0, 0, 0): 1}  # (f's used, b's used, key) -> count
    for _ in range(c + backs):
        nxt: dict[tuple[int, int, int], int] = {}
        for (fs, bs, v), n in ways.items():
            if fs < c:
                k = (fs + 1, bs, v + 1)
                nxt[k] = nxt.get(k, 0) + n
            if bs < backs and v > 0:
                k = (fs, bs + 1, v - 1)
                nxt[k] = nxt.get(k, 0) + n
        ways = nxt
    return ways.get((c, backs, d), 0)


# ------------------------------------------------------------------- formulas


def theorem2_formula(length: int, energy: int) -> Fraction:
    """The paper's closed form 3^(L-1) + 2*3^(l-1), exactly (it is not an integer at l = 0)."""
    return Fraction(3) ** (length - 1) + 2 * Fraction(3) ** (energy - 1)


def theorem2_proof_sum(length: int, energy: int) -> int:
    """The proof's own count before its closed form: 3^l * (1 + 1 + 4 + ... + 4^(L-l-1))."""
    return 3**energy * (1 + sum(4**j for j in range(length - energy)))


def theorem2_corrected(length: int, energy: int, actions: Sequence[int] = ALL_ACTIONS) -> int:
    """k^l * (1 + ((k+1)^(L-l) - 1) / k), k = non-e actions: l free moves after an e-ended prefix."""
    k = sum(1 for a in actions if a != E)
    return k**energy * (1 + ((k + 1) ** (length - energy) - 1) // k)


def poly_mul(p: Sequence[int], q: Sequence[int]) -> list[int]:
    """Product of two polynomials given as coefficient lists, lowest power first."""
    out = [0] * (len(p) + len(q) - 1)
    for i, a in enumerate(p):
        for j, b in enumerate(q):
            out[i + j] += a * b
    return out


def theorem3_coefficients() -> list[int]:
    """a_0..a_12 of (z^5+z^4+z^3+z^2+z+1)(z^4+z^2+1)(z^3+1), the paper's Equation (4)."""
    return poly_mul(poly_mul([1] * 6, [1, 0, 1, 0, 1]), [1, 0, 0, 1])


# What the paper says about Equation (4): "a_0 = 1, a_6 = 3, a_12 = 1".
PAPER_STATED_COEFFICIENTS: dict[int, int] = {0: 1, 6: 3, 12: 1}


def theorem3_bound(c: int, d: int) -> int:
    """Sum over 6k + n = C - d of a_n * binom(k+2, 2): coefficient of z^(C-d) in Eq. (11)."""
    target = c - d
    if target < 0:
        return 0
    a = theorem3_coefficients()
    return sum(
        a[n] * comb((target - n) // 6 + 2, 2)
        for n in range(len(a))
        if n <= target and (target - n) % 6 == 0
    )


def partitions_into_1_2_3(m: int) -> int:
    """Partitions of m into parts 1, 2, 3: what 1/((1-z)(1-z^2)(1-z^3)) counts (Eq. 9)."""
    if m < 0:
        return 0
    return sum(1 for threes in range(m // 3 + 1) for twos in range((m - 3 * threes) // 2 + 1))


# --------------------------------------------------------------------- checks


def check_theorem2(max_length: int) -> list[Row]:
    """Compare Theorem 2 with enumeration for every L in 0..max_length and l in 0..L.

    Four models: the paper's formula against the full 6-action count and against
    the 1-D (f, b, p, e) count; the proof's intermediate sum and a corrected
    closed form against the counts they describe.
    """
    _check_length("max_length", max_length)
    full = energy_counts(max_length, ALL_ACTIONS)
    one_d = energy_counts(max_length, ONE_D_ACTIONS)
    rows: list[Row] = []
    for length in range(max_length + 1):
        for energy in range(length + 1):
            params = (("L", length), ("l", energy))
            paper = theorem2_formula(length, energy)
            cases = [
                (MODEL_2_FULL, full[length][energy], paper),
                (MODEL_2_ONE_D, one_d[length][energy], paper),
                (
                    MODEL_2_PROOF_SUM,
                    one_d[length][energy],
                    Fraction(theorem2_proof_sum(length, energy)),
                ),
                (
                    MODEL_2_CORRECTED,
                    full[length][energy],
                    Fraction(theorem2_corrected(length, energy)),
                ),
            ]
            for model, enumerated, formula in cases:
                rows.append(Row(2, model, params, enumerated, formula, enumerated == formula))
    return rows


def check_theorem3(max_f: int, max_length: int | None = None) -> list[Row]:
    """Compare Theorem 3's lower bound with enumeration for C in 0..max_f, d in 0..C.

    The f,b model counts the orderings the paper's generating function is about
    (C f's, C-d b's, every b moves). With max_length, the full 6-action histories
    of length <= max_length are counted too; the bound needs length >= 2C - d there.
    """
    _check_length("max_f", max_f)
    if max_length is not None:
        _check_length("max_length", max_length)
        full = suffix_counts(max_length, max_f, ALL_ACTIONS)[max_length]
    rows: list[Row] = []
    for c in range(max_f + 1):
        for d in range(c + 1):
            params = (("C", c), ("d", d))
            bound = theorem3_bound(c, d)
            cases = [(MODEL_3_FB, moving_fb_count(c, d))]
            if max_length is not None:
                cases.append((f"{MODEL_3_FULL}={max_length}", full.get((c, d), 0)))
            for model, enumerated in cases:
                rows.append(Row(3, model, params, enumerated, Fraction(bound), enumerated >= bound))
    return rows


# --------------------------------------------------------------------- report


def _fmt(x: Fraction | int) -> str:
    return str(x)


def _verdict(rows: Sequence[Row], model: str, relation: str) -> str:
    """One line: how many cases hold for this model, and the first one that does not."""
    mine = [r for r in rows if r.model == model]
    if not mine:
        return ""
    theorem = mine[0].theorem
    names = ", ".join(name for name, _ in mine[0].params)
    good = sum(r.holds for r in mine)
    line = f"Theorem {theorem} [{model}]: {relation} {good} of {len(mine)} ({names}) cases"
    bad = next((r for r in mine if not r.holds), None)
    if bad is None:
        return line + "; no mismatch"
    where = ", ".join(f"{n}={v}" for n, v in bad.params)
    return (
        line + f"; first mismatch {where}: enumerated {bad.enumerated}, formula {_fmt(bad.formula)}"
    )


def _table(rows: Sequence[Row]) -> list[str]:
    """One line per parameter set, one column per model: 'enumerated vs formula ok/NO'."""
    models = list(dict.fromkeys(r.model for r in rows))
    by_params: dict[tuple, dict[str, Row]] = {}
    for r in rows:
        by_params.setdefault(r.params, {})[r.model] = r
    cells = []
    for params, per_model in by_params.items():
        left = " ".join(f"{n}={v:<2}" for n, v in params)
        right = []
        for m in models:
            r = per_model.get(m)
            right.append(
                ""
                if r is None
                else f"{r.enumerated} vs {_fmt(r.formula)} {'ok' if r.holds else 'NO'}"
            )
        cells.append((left, right))
    widths = [max([len(m)] + [len(c[1][i]) for c in cells]) for i, m in enumerate(models)]
    left_w = max([len(c[0]) for c in cells] + [6])
    lines = [" " * left_w + " | " + " | ".join(m.ljust(w) for m, w in zip(models, widths))]
    lines.append("-" * len(lines[0]))
    for left, right in cells:
        lines.append(
            left.ljust(left_w) + " | " + " | ".join(x.ljust(w) for x, w in zip(right, widths))
        )
    return lines


def format_report(rows2: Sequence[Row], rows3: Sequence[Row]) -> str:
    """Plain-text tables ('enumerated vs formula') followed by one verdict line per model."""
    out = ["Theorem 2: states of length <= L with energy key l; paper: 3^(L-1) + 2*3^(l-1)"]
    out += _table(rows2) if rows2 else ["(no cases)"]
    out.append("")
    out.append(
        "Theorem 3: C f's after the last e, vertical key d; paper: >= sum a_n*binom(k+2,2), 6k+n=C-d"
    )
    out += _table(rows3) if rows3 else ["(no cases)"]
    out.append("")
    out.append("Verdicts:")
    for model in dict.fromkeys(r.model for r in rows2):
        out.append(_verdict(rows2, model, "formula matches"))
    for model in dict.fromkeys(r.model for r in rows3):
        out.append(_verdict(rows3, model, "bound holds in"))
    a = theorem3_coefficients()
    stated = ", ".join(f"a_{n}={v}" for n, v in PAPER_STATED_COEFFICIENTS.items())
    computed = ", ".join(f"a_{n}={a[n]}" for n in PAPER_STATED_COEFFICIENTS)
    wrong = [n for n, v in PAPER_STATED_COEFFICIENTS.items() if a[n] != v]
    verdict = "agrees" if not wrong else "differs at " + ", ".join(f"a_{n}" for n in wrong)
    out.append(f"Theorem 3 [Equation (4)]: computed {computed}; paper states {stated}; {verdict}")
    out.append("")
    out.append(
        "Notes: the proof of Theorem 2 counts 3^l suffixes and 1 + 1 + 4 + ... + 4^(L-l-1) prefixes,"
    )
    out.append(
        "i.e. the 1-D world (f, b, p, e); that sum is right, but its closed form (3^(L-l)-1)/3 + 1"
    )
    out.append(
        "should be (4^(L-l)-1)/3 + 1, so the printed formula holds in the 1-D world only when l = L,"
    )
    out.append(
        "and with all 6 actions only at L = 0. Theorem 3's bound is the number of partitions of"
    )
    out.append(
        "C-d into parts 1, 2, 3; with a length bound L the 6-action count is 0 whenever 2C - d > L,"
    )
    out.append(
        "so there the bound fails for want of length, not because the argument is wrong. The bound"
    )
    out.append(
        "uses the computed a_n (a_6 = 4, which Eq. (10) requires); with the paper's a_6 = 3 it would"
    )
    out.append("undercount the partitions for C - d = 6, 12, ...")
    return "\n".join(out)


def main(max_length: int = 8) -> str:
    """Full report for Theorem 2 up to max_length and Theorem 3 with C up to max_length."""
    _check_length("max_length", max_length)
    return format_report(check_theorem2(max_length), check_theorem3(max_length, max_length))


if __name__ == "__main__":
    print(main())
