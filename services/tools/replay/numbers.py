"""The action-value panel's numbers: per step, Q(s, ·), T1 and T2 as a few lines of text
(`steps/state`'s TextDocument, in a view beside the lanes: a bar's length on the log scale
tells the decade, not the value).

    T1      p 5.6e-5 · r -4.1e-9 · others 0
    T2      0

A table's actions with a value other than 0, each with its value (two significant
digits); only the tables the step has (Q(s,·) on a guided state, T1 and T2 on a tabled
one). In the per-step rows the view already has (no row of its own): about 9 bytes a step
in the .rrd. Π* and the action taken are the marks' labels (`styles`, static): a line of
them here took 8 bytes a step more, a column per action with every value written out 23.
"""

from __future__ import annotations

import numpy as np

from asmq.services.tools.replay.layout import ACTIONS


def number(v: float) -> str:
    """Two significant digits, short: `0`, `0.25`, `-1.2e-3`, `1`, `12`."""
    if v == 0:
        return "0"
    if 1e-2 <= abs(v) < 99.5:
        return f"{v:.2g}"
    mantissa, exponent = f"{v:.1e}".split("e")
    return f"{mantissa.removesuffix('.0')}e{int(exponent)}"


def table_line(title: str, values) -> str:
    """`T1      p 5.6e-5 · r -4.1e-9 · others 0`, `T2      0` (every action 0)."""
    shown = [f"{ACTIONS[a]} {number(float(v))}" for a, v in enumerate(values) if v != 0]
    if not shown:
        return f"{title.ljust(8)}0"
    rest = " · others 0" if len(shown) < len(values) else ""
    return title.ljust(8) + " · ".join(shown) + rest


def step_texts(q: np.ndarray, t1: np.ndarray, t2: np.ndarray) -> list[str]:
    """One text per step. `q` (n, 6): all 0 where s is not guided; `t1`, `t2` (n, 6): NaN
    where untabled."""
    out = []
    guided = np.any(q != 0, axis=1)
    tabled = ~np.isnan(t1[:, 0])
    for i in range(len(q)):
        lines = []
        if guided[i]:
            lines.append(table_line("Q(s,·)", q[i]))
        if tabled[i]:
            lines += [table_line("T1", t1[i]), table_line("T2", t2[i])]
        if not lines:
            lines.append("no table at this step")
        out.append("\n".join(lines))
    return out
