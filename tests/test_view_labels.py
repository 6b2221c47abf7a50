"""The view's words: the policy panel's titles (steps and steps / T*, above their small
maps, clear of the paths) and the map's task numbers (as many as fit beside the next
cell's, every one on hover), read back from real .rrd files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from asmq.config import preset
from asmq.dataset import generate_dataset
from asmq.services.tools.replay import layout
from asmq.services.tools.replay.maps import CELL_PX, LABEL_GAP_PX, fitted_labels, label_px
from asmq.services.tools.replay.policy import COLUMNS, PolicyPanel, panel_bounds
from asmq.services.tools.replay.styles import dataset_fields, log_static

TEXT_UNITS = 1.7  # a title's text below its point: 5 px + ~17 px, at ~13 px a cell


def static_rows(path: Path) -> dict[str, object]:
    """Entity path -> its static record batch."""
    from rerun.chunk import RrdReader

    return {str(c.entity_path): c.to_record_batch() for c in RrdReader(path).stream()
            if c.is_static}


def first(batch, name: str) -> list:
    return batch.column(name).to_pylist()[0]


def recorded(path: Path, write) -> dict[str, object]:
    import rerun as rr

    rec = rr.RecordingStream("asmq-test", recording_id="labels")
    rec.save(path)
    write(rec)
    rec.flush()
    rec.disconnect()
    return static_rows(path)


def paper_dataset() -> dict:
    tasks = generate_dataset(preset("paper")).tasks
    return {"tasks": [{"right": t.right, "forward": t.forward} for t in tasks]}


def test_policy_titles_give_steps_over_t_star_above_the_paths(tmp_path):
    dataset = {"tasks": [{"right": 1, "forward": 4}, {"right": 3, "forward": 1},
                         {"right": 4, "forward": 2}]}
    fields = dataset_fields(dataset)
    # paths that reach the map's top row (a path drawn over a title hid it: `g2•0`)
    climb = np.array([0, 1, 2, 3, 4, 4, 3, 2, 1, 0]), np.array([0, 0, 0, 0, 0, 1, 1, 1, 1, 0])
    scores = {1: (0, 6000, 700), 2: (3, 2372, 721), 3: (3, 1420, 0)}
    count = COLUMNS + 2  # two rows of small maps

    def write(rec):
        panel = PolicyPanel(rec, "runs/r", fields, len(fields))
        for k in range(1, count + 1):
            x, y = climb[1] + (k % 2), climb[0]
            if k == 5:  # an early policy flying far off, up, then right, then back
                up = np.arange(31)
                x = np.concatenate([np.ones(31), 1 + up[1:], np.full(30, 31)]).astype(int)
                y = np.concatenate([up, np.full(30, 30), 30 - up[1:]]).astype(int)
            panel.add(k, True, x, y)
            tasks, steps, optimal = scores.get(k, (3, 100 * k, 50))
            panel.score(k, True, tasks, steps, optimal)
        assert panel.log()

    rows = recorded(tmp_path / "policy.rrd", write)
    titles = first(rows["/runs/r/policy/labels"], "Points2D:labels")
    assert titles[:3] == ["g1: 0/3 tasks", "g2: 2,372 = 3.29 T*", "g3: 1,420"]
    assert titles[3] == "g4: 400 = 8.00 T*"
    at = np.array(first(rows["/runs/r/policy/labels"], "Points2D:positions"))
    strips = [np.array(s) for s in first(rows["/runs/r/policy/paths"], "LineStrips2D:strips")]
    dots = np.concatenate([np.array(first(rows["/runs/r/policy/fields"],
                                          "Points2D:positions"))] + strips)
    x_range, y_range = panel_bounds(dataset, count)
    for (tx, ty) in at:
        # no dot (a field or a path) where the title's text hangs, nor just above it
        near = dots[(np.abs(dots[:, 0] - tx) <= 4.0) & (dots[:, 1] > ty - 0.5)
                    & (dots[:, 1] < ty + TEXT_UNITS)]
        assert not len(near), (tx, ty, near)
        # the title's own map lies below it, and the title in the panel's bounds
        assert len(dots[(np.abs(dots[:, 0] - tx) <= 4.0) & (dots[:, 1] > ty)])
        assert x_range[0] <= tx <= x_range[1] and y_range[0] <= ty <= y_range[1]
    # every dot inside the panel's bounds (a path flying off is cut off at its map's box)
    assert (dots[:, 1] >= y_range[0]).all() and (dots[:, 0] <= x_range[1]).all()


def test_map_task_numbers_fit_beside_each_other_and_hover_lists_them_all(tmp_path):
    dataset = paper_dataset()

    rows = recorded(tmp_path / "map.rrd",
                    lambda rec: log_static(rec, "runs/r", "r", (0, 0, 255), dataset))
    fields, shown = rows["/runs/r/map/fields"], rows["/runs/r/map/field_labels"]
    cells = np.array(first(fields, "Points2D:positions"))
    full = first(fields, "Points2D:labels")
    # the dots carry every task number (the hover), each task once, the labels are hidden
    assert sorted(int(k) for label in full for k in label.split(",")) == list(range(80))
    assert first(fields, "Points2D:show_labels") in (False, [False])
    assert first(shown, "Points2D:show_labels") in (True, [True])
    # one shown label per cell, at the cell: its first task and maybe more, then `+k`
    assert np.array_equal(np.array(first(shown, "Points2D:positions")), cells)
    labels = first(shown, "Points2D:labels")
    assert len(labels) == len(full)
    for short, whole in zip(labels, full):
        numbers = whole.split(",")
        assert short == whole or short.startswith(numbers[0])
        if short != whole:
            assert short.endswith("+") or short.split(",+")[1].isdigit()
    # no two labels of a row overlap; as they were (every number), some did
    def overlaps(texts):
        bad = 0
        for y in set(cells[:, 1].tolist()):
            row = sorted((x, t) for (x, yy), t in zip(cells.tolist(), texts) if yy == y)
            for (xa, a), (xb, b) in zip(row, row[1:]):
                bad += (label_px(a) + label_px(b)) / 2 > (xb - xa) * CELL_PX - LABEL_GAP_PX
        return bad

    assert overlaps(full) > 5
    assert overlaps(labels) == 0
    # where there is room, every number stays
    lonely = fitted_labels(np.array([[1.0, -3.0], [5.0, -3.0]]), [[3, 30, 57], [4]])
    assert lonely == ["3,30,57", "4"]
    assert fitted_labels(np.array([[1.0, -3.0], [2.0, -3.0]]), [[1, 16, 21, 30], [2]])[0] in (
        "1,16,+2", "1,+3", "1+")


def test_the_map_entities_are_listed():
    assert "map/field_labels" in layout.MAP_ENTITIES


def test_the_numbers_at_a_step_read_as_numbers():
    """Q, T1, T2 with two significant digits (the actions at 0 said once): what the bars'
    log scale gives only as a decade."""
    from asmq.services.tools.replay.numbers import number, step_texts

    assert [number(v) for v in (0.0, 0.25, 12.0, 999.0, 1.0, -0.001234, 5e-21)] == [
        "0", "0.25", "12", "1e3", "1", "-1.2e-3", "5e-21"]
    q = np.zeros((3, 6), np.float32)
    q[1] = [0.81, 0.12, 0, -1e-10, 1e-3, 1]
    t1 = np.full((3, 6), np.nan, np.float32)
    t1[0] = [1.2e-3, 0, -4.1e-9, 3.3e-2, 0, 1]
    t2 = t1.copy()
    t2[0] = 0
    texts = step_texts(q, t1, t2)
    assert texts[0].splitlines() == [
        "T1      f 1.2e-3 · l -4.1e-9 · r 0.033 · e 1 · others 0", "T2      0"]
    assert texts[1] == "Q(s,·)  f 0.81 · b 0.12 · r -1e-10 · p 1e-3 · e 1 · others 0"
    assert texts[2] == "no table at this step"


def test_the_marks_say_pi_star_and_the_action_taken_in_words(tmp_path):
    """Each mark's class has a short label the view shows below it (Π*, a, a Π*), the
    empty mark none: Π* and the action taken read as words, logged once."""
    rows = recorded(tmp_path / "marks.rrd",
                    lambda rec: log_static(rec, "runs/r", "r", (0, 0, 255), paper_dataset()))
    (context,) = first(rows["/runs/r"], "AnnotationContext:context")
    labels = {c["class_id"]: c["class_description"]["info"]["label"] for c in context}
    assert (labels[layout.OPTIMAL_CLASS], labels[layout.TAKEN_CLASS],
            labels[layout.TAKEN_OPTIMAL_CLASS], labels[layout.EMPTY_CLASS]) == (
        "Π*", "a", "a Π*", None)
    assert first(rows["/runs/r/steps/state"], "Boxes2D:show_labels") in (True, [True])
