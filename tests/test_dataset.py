import json
import math

import pytest

from asmq.config import build_config
from asmq.dataset import Dataset, DatasetError, Task, generate_dataset


def test_generation_follows_spec_section_1():
    ds = generate_dataset(build_config("paper"))
    assert len(ds.tasks) == 80
    for t in ds.tasks:
        assert 300 <= t.distance_m <= 900 and 250 <= t.area_m2 <= 750
        assert 0 <= t.theta <= math.pi / 2
        forward = math.ceil(t.distance_m * math.cos(t.theta) / 120 - 1e-9)
        right = math.ceil(t.distance_m * math.sin(t.theta) / 120 - 1e-9)
        assert (t.forward, t.right) == ((forward, right) if forward or right else (1, 0))
        assert t.sprays == math.ceil(t.area_m2 / 500 - 1e-9)
        assert t.sprays in (1, 2)


def test_one_d_layout_puts_fields_straight_ahead():
    ds = generate_dataset(build_config("small", overrides={"farm.layout": "1d"}))
    assert all(t.right == 0 and t.theta == 0 and t.forward >= 3 for t in ds.tasks)


def test_seeded_and_reproducible():
    a = generate_dataset(build_config("small"))
    b = generate_dataset(build_config("small"))
    c = generate_dataset(build_config("small", overrides={"dataset_seed": 1}))
    assert a.tasks == b.tasks and a.tasks != c.tasks


def test_save_and_load_round_trip(tmp_path):
    ds = generate_dataset(build_config("small"))
    path = ds.save(tmp_path / "ds.json")
    back = Dataset.load(path)
    assert back == ds
    assert json.loads(path.read_text())["format"] == "asmq-dataset"


@pytest.mark.parametrize(
    "content, needle",
    [
        ("not json", "not valid JSON"),
        ('{"tasks": []}', "not an asmq dataset"),
        ('{"format": "asmq-dataset", "version": 9}', "unsupported dataset version"),
        (
            '{"format": "asmq-dataset", "version": 1, "seed": 0, "uav": {}, "farm": {}, '
            '"tasks": [{"forward": 0, "right": 0, "sprays": 1}]}',
            "invalid dataset",
        ),
    ],
)
def test_bad_dataset_files(tmp_path, content, needle):
    path = tmp_path / "ds.json"
    path.write_text(content)
    with pytest.raises(DatasetError, match=needle):
        Dataset.load(path)
    with pytest.raises(DatasetError, match="not found"):
        Dataset.load(tmp_path / "missing.json")


def test_task_validation():
    with pytest.raises(ValueError):
        Task(0, 0, 1)
    with pytest.raises(ValueError):
        Task(1, 0, 0)
    assert Task(3, 1, 2).moves == 4
