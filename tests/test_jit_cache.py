"""Compilation is cached across processes: a second process compiles nothing, and says
nothing about compiling (`asmq.jit`)."""

import json
import os
import subprocess
import sys
from pathlib import Path

# One process's worth of the project's compiled code: every tabular learner, a greedy
# episode, the scorer (on records and on decoded columns, as the evaluator calls it), the
# codec both ways, and a replay of the shipped sample (the per-step panels' kernels).
# Prints what it compiled and numba's own cache statistics.
CHILD = r"""
import json, sys
import numba
import numpy as np
from asmq.config import build_config
from asmq.metrics import SCORED_COLUMNS, Scorer
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.codec import decode_step_block, encode_step_block
from asmq.schemas.eval_codec import encode_eval_block
from asmq.training import make_learner
from tests.conftest import short_battery_config

for algo in ("q", "asm", "asm-bootstrap"):
    learner = make_learner(short_battery_config(**{"learner.algo": algo}))
    scorer = Scorer.for_dataset(learner.dataset)
    for greedy in (False, True):
        records = learner.run_episode(greedy=greedy).records
        scores, optimal, remaining = scorer.score_columns(records)
        payload = encode_step_block(records, 0, 0, greedy, 0, True)
        msg = pb.StepBlockForScoring.FromString(payload)
        scorer.score_columns({name: getattr(msg, name) for name in SCORED_COLUMNS})
        decode_step_block(payload)
        encode_eval_block(0, 0, greedy, 0, scores, optimal, remaining)

import tempfile
from pathlib import Path
from asmq.services.tools.replay.write import replay
with tempfile.TemporaryDirectory() as tmp:
    replay([[Path(sys.argv[1])]], Path(tmp) / "sample.rrd", steps="all")

import asmq.jit
dispatchers = [obj for name, module in list(sys.modules.items())
               if name.split(".")[0] == "asmq" and module is not None
               for obj in vars(module).values()
               if isinstance(obj, numba.core.registry.CPUDispatcher)]
used = [d for d in dispatchers if d.signatures]
print(json.dumps({
    "compiled": asmq.jit.compilations(),
    "misses": sum(sum(d.stats.cache_misses.values()) for d in used),
    "hits": sum(sum(d.stats.cache_hits.values()) for d in used),
    "used": sorted(f"{d.py_func.__module__}.{d.__name__}" for d in used),
}))
"""


def run_child():
    sample = Path(__file__).resolve().parents[1] / "recordings" / "sample.mcap"
    out = subprocess.run([sys.executable, "-c", CHILD, str(sample)], capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


def test_a_second_process_compiles_nothing():
    run_child()  # compiles what is not cached yet (and caches it)
    second, stderr = run_child()
    assert second["compiled"] == [], second["compiled"]
    assert second["misses"] == 0
    assert second["hits"] > 0
    for name in ("asmq.fast.run_steps", "asmq.oracle.score_block",
                 "asmq.schemas.eval_codec._eval_fields",
                 "asmq.services.tools.replay.kernels.state_rows",
                 "asmq.services.tools.replay.kernels.q_rows"):
        assert name in second["used"], second["used"]
    assert "compiling" not in stderr


def test_compiling_is_announced_once(tmp_path):
    """With an empty cache folder everything compiles, and one line says so."""
    code = ("from asmq.oracle import score_block, c_star\n"
            "import numpy as np\n"
            "c_star(np.zeros((1, 2, 3), np.int64), np.zeros((1, 2), np.int64),"
            " np.zeros(1, np.int64), np.zeros(1, np.int64), np.ones(1, np.int64),"
            " 3, 0, 0, 0, 0, 0)\n"
            "import asmq.jit; print(len(asmq.jit.compilations()))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=600, env={**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)})
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.split()[-1]) >= 1
    notes = [line for line in out.stderr.splitlines() if "compiling" in line]
    assert len(notes) == 1 and notes[0].startswith("asmq: compiling"), out.stderr


def test_preparing_a_learner_changes_nothing():
    """`Learner.prepare()` (what `asmq train` calls before its clock starts) loads the
    compiled loop and leaves the run exactly as it would be."""
    from asmq.training import make_learner
    from tests.conftest import short_battery_config

    config = short_battery_config(**{"learner.algo": "asm-bootstrap"})
    plain, prepared = make_learner(config), make_learner(config)
    prepared.prepare()
    for episode in range(3):
        a, b = plain.run_episode(greedy=episode == 2), prepared.run_episode(greedy=episode == 2)
        assert a.records.tobytes() == b.records.tobytes()
        assert a.summary.total_steps == b.summary.total_steps
