"""Every speed figure of the core from one run on one machine, as steps/s and as ratios.

    python benchmarks/bench_all.py                 # paper preset, 300 episodes
    python benchmarks/bench_all.py --episodes 100 --repeat 1

Measured, on the paper preset and the same seed:
- plain Python: `baselines.PlainASM`, the `asm` learner as a Python user writes it (dicts
  keyed by node, lists of six floats, no records), over its first `--plain-episodes`;
- bare numba loop: `baselines.bare_q_episode`, tabular Q-learning over the same history
  states with nothing else (the limit for one step of this kind), and the same loop calling
  one compiled helper with array arguments (`kernels.step_physical`) for the step rule;
- compiled asm loop: `asmq.fast.run_steps` as `asmq train` drives it (records into a
  buffer, no scoring), median-free: all `--episodes` after a warm-up episode;
- `asmq train --quiet`: its own steps/s (training, and scoring on a second thread beside
  the loop: `asmq.training.ScoringThread`; the loop's first call included) and its whole
  wall time (start-up and imports too);
- `asmq run` (trainer, evaluator and recorder, three processes on loopback), recorded and
  scored end to end: steady state (steps between the first and the last step block reaching
  the recorder) and the whole command, and the CPU it costs per recorded step, all processes
  together (`bench_services.recorded_run`: the steady window read from /proc, the whole
  command from the children's rusage), with context switches and page faults; `asm` once a
  round, right after that round's `asmq train` (the ratio is the median of those pairs),
  `asm-bootstrap` once;
- `asmq replay --steps all` of the `asm` recording, whole command;
- bytes per recorded step for both runs, and what each StepBlock column costs (its bytes
  zstd-compressed on their own, per 1 MiB of messages, as the recorder's chunks are).

The machine is shared: `--repeat` runs the in-process loops, `asmq train` and the recorded
`asm` run that many times, interleaved, and keeps each rate's best (the CPU per step and the
run/train ratio: their medians). Targets: `asmq train` >= 40x plain Python and within 1.3x
of the compiled loop; a recorded and scored run's steady rate <= 3x the time of `asmq train`
(moonshot 2x) and <= 700 ns of CPU per recorded step over all its processes; <= 13 B/step
for asm and <= 36 for asm-bootstrap; replay >= `asmq train`.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from baselines import BareQ, PlainASM  # noqa: E402
from bench_services import recorded_run as services_run  # noqa: E402
from bench_services import train_rate  # noqa: E402

from asmq.config import build_config  # noqa: E402
from asmq.dataset import generate_dataset  # noqa: E402
from asmq.training import make_learner  # noqa: E402

ASMQ = [sys.executable, "-m", "asmq"]


def plain_rate(dataset, max_steps: int, episodes: int) -> float:
    learner = PlainASM(dataset, max_steps)
    started = time.perf_counter()
    steps = sum(learner.run_episode() for _ in range(episodes))
    return steps / (time.perf_counter() - started)


def bare_rate(dataset, max_steps: int, episodes: int, with_helper: bool) -> float:
    BareQ(dataset, max_steps, 1, with_helper=with_helper).run_episode()  # loads the cache
    bare = BareQ(dataset, max_steps, episodes, with_helper=with_helper)
    started = time.perf_counter()
    steps = sum(bare.run_episode() for _ in range(episodes))
    return steps / (time.perf_counter() - started)


def loop_rate(config, dataset, episodes: int) -> tuple[float, int]:
    """The compiled loop over the run `asmq train` makes: its steps / its time in the loop."""
    make_learner(config, dataset).run_episode(copy_records=False)  # loads the cache
    learner = make_learner(config, dataset)
    steps, seconds = 0, 0.0
    for _ in range(episodes):
        summary = learner.run_episode(copy_records=False).summary
        steps += summary.total_steps
        seconds += summary.wall_seconds
    return steps / seconds, steps


def recorded_run(algo: str, episodes: int, out: Path) -> dict:
    """`bench_services.recorded_run`, its recording kept, and its columns' costs."""
    run = services_run(algo, episodes, out, keep=True)
    run["columns"] = column_costs(run["recording"], run["steps"])
    return run


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, pos


def _fields(payload: bytes):
    """(field number, bytes of its value) for each field of a protobuf message."""
    pos = 0
    while pos < len(payload):
        tag, pos = _varint(payload, pos)
        number, wire = tag >> 3, tag & 7
        start = pos
        if wire == 0:
            _, pos = _varint(payload, pos)
        elif wire == 2:
            size, start = _varint(payload, pos)
            pos = start + size
        elif wire == 1:
            pos += 8
        elif wire == 5:
            pos += 4
        else:
            raise ValueError(f"wire type {wire}")
        yield number, payload[start:pos]


def column_costs(recording, steps: int) -> dict[str, tuple[float, float]]:
    """Per StepBlock column: (raw B/step, zstd B/step), each column's bytes compressed on
    their own per 1 MiB of step messages (the recorder's chunk size)."""
    import zstandard

    from asmq.schemas import asmq_v1_pb2 as pb

    names = {f.number: f.name for f in pb.StepBlock.DESCRIPTOR.fields}
    raw: dict[str, int] = defaultdict(int)
    packed: dict[str, int] = defaultdict(int)
    streams: dict[str, bytearray] = defaultdict(bytearray)
    size = 0

    def close_chunk():
        for name, data in streams.items():
            raw[name] += len(data)
            packed[name] += len(zstandard.compress(bytes(data)))
        streams.clear()

    for message in recording.iter_raw("/steps"):
        for number, value in _fields(message.data):
            streams[names[number] if number >= 10 else "(header)"] += value
        size += len(message.data)
        if size >= 1 << 20:
            close_chunk()
            size = 0
    close_chunk()
    return {name: (raw[name] / steps, packed[name] / steps) for name in raw}


def replay_rate(mcap: Path, steps: int, out: Path) -> tuple[float, float]:
    started = time.perf_counter()
    subprocess.run([*ASMQ, "replay", str(mcap), "-o", str(out), "--steps", "all", "--quiet"],
                   check=True, capture_output=True)
    wall = time.perf_counter() - started
    return steps / wall, wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=300,
                        help="episodes of the compiled loop, train and run (default 300)")
    parser.add_argument("--plain-episodes", type=int, default=3)
    parser.add_argument("--repeat", type=int, default=3,
                        help="interleaved repeats of the loops and train; the best is kept")
    args = parser.parse_args()

    config = build_config("paper", overrides={"learner.algo": "asm", "episodes": args.episodes})
    dataset = generate_dataset(config)
    max_steps = config.env.max_steps
    best: dict[str, float] = defaultdict(float)
    train_wall = float("inf")
    pairs = []  # (asmq train steps/s, the recorded asm run after it)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for _ in range(args.repeat):
            best["plain"] = max(best["plain"], plain_rate(dataset, max_steps,
                                                          args.plain_episodes))
            best["bare"] = max(best["bare"], bare_rate(dataset, max_steps, args.episodes, False))
            best["bare+helper"] = max(best["bare+helper"],
                                      bare_rate(dataset, max_steps, args.episodes, True))
            rate, loop_steps = loop_rate(config, dataset, args.episodes)
            best["loop"] = max(best["loop"], rate)
            rate, wall, train_steps = train_rate("asm", args.episodes)
            best["train"] = max(best["train"], rate)
            train_wall = min(train_wall, wall)
            if pairs:  # only the last round's recording is kept
                for file in folder.glob(f"{pairs[-1][1]['path'].stem}*"):
                    if file.is_file():
                        file.unlink()
            pairs.append((rate, recorded_run("asm", args.episodes, folder)))
        runs = {"asm": max((run for _, run in pairs), key=lambda run: run["steady"]),
                "asm-bootstrap": recorded_run("asm-bootstrap", args.episodes, folder)}
        replay, replay_wall = replay_rate(pairs[-1][1]["path"], pairs[-1][1]["steps"],
                                          folder / "replay.rrd")

    plain, train = best["plain"], best["train"]
    run = runs["asm"]
    ratio = statistics.median(t / r["steady"] for t, r in pairs)
    cpu = statistics.median(r["ns_steady"] for _, r in pairs)
    print(f"paper preset, seed 0, {args.episodes} episodes ({train_steps:,} steps of asm; "
          f"the loop made {loop_steps:,}); best of {args.repeat} interleaved; "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    print(f"{'':44}{'steps/s':>12}{'x plain':>9}{'x train':>9}")
    rows = [
        ("plain-Python asm learner (dicts, lists)", plain),
        ("bare numba tabular Q loop", best["bare"]),
        ("bare loop + one helper with array args", best["bare+helper"]),
        ("compiled asm loop (asmq.fast)", best["loop"]),
        ("asmq train (loop; scores beside it)", train),
        ("asmq run, recorded+scored, steady", run["steady"]),
        ("asmq run, whole command", run["steps"] / run["wall"]),
        ("asmq replay --steps all, whole command", replay),
    ]
    for name, rate in rows:
        print(f"{name:<44}{rate:>12,.0f}{rate / plain:>8.1f}x{rate / train:>8.2f}x")
    print(f"asmq train, whole command incl. start-up: {train_wall:.2f} s; asmq run: "
          f"{run['wall']:.2f} s; asmq replay: {replay_wall:.2f} s")
    each = ", ".join(f"{t / r['steady']:.2f}" for t, r in pairs)
    print(f"asmq run / asmq train, steady, median of {len(pairs)} pairs: {ratio:.2f}x ({each})")
    print("CPU per recorded step, all processes (steady window; whole command incl. "
          "start-up), context switches and page faults per 1,000 steps:")
    for label, r in [*((f"asm, round {i}", r) for i, (_, r) in enumerate(pairs)),
                     ("asm-bootstrap", runs["asm-bootstrap"])]:
        print(f"  {label:<16} {r['ns_steady']:6.0f} ns/step ({r['ns_all']:5.0f} whole)  "
              f"{r['switches']:5.1f} switches  {r['faults']:5.1f} faults")
        print(f"  {'':<16} by process, steady: " + ", ".join(
            f"{role} {ns:.0f}" for role, ns in r["ns_by_role"].items()))
    print("bytes per recorded step (MCAP file / steps):")
    for algo, r in runs.items():
        print(f"  {algo:<14} {r['bytes'] / r['steps']:6.2f} B/step  ({r['steps']:,} steps, "
              f"{r['bytes'] / 2**20:.1f} MiB; steady {r['steady']:,.0f} steps/s)")
    print("StepBlock columns, B/step raw and zstd-compressed alone per 1 MiB:")
    names = sorted(runs["asm-bootstrap"]["columns"],
                   key=lambda n: -runs["asm-bootstrap"]["columns"][n][1])
    print(f"  {'column':<16}{'asm raw':>9}{'zstd':>7}{'boot raw':>10}{'zstd':>7}")
    for name in names:
        a = runs["asm"]["columns"].get(name, (0.0, 0.0))
        b = runs["asm-bootstrap"]["columns"][name]
        print(f"  {name:<16}{a[0]:>9.2f}{a[1]:>7.2f}{b[0]:>10.2f}{b[1]:>7.2f}")
    boot = runs["asm-bootstrap"]
    checks = [
        ("asmq train >= 40x plain Python", train / plain >= 40, f"{train / plain:.1f}x"),
        ("asmq train within 1.3x of the compiled loop", best["loop"] / train <= 1.3,
         f"{best['loop'] / train:.2f}x"),
        ("recorded+scored run <= 3x the time of asmq train (steady; moonshot 2x)",
         ratio <= 3, f"{ratio:.2f}x"),
        ("<= 700 ns of CPU per recorded step, all processes (steady)", cpu <= 700,
         f"{cpu:.0f} ns"),
        ("asm <= 13 B/step", run["bytes"] / run["steps"] <= 13,
         f"{run['bytes'] / run['steps']:.2f} B/step"),
        ("asm-bootstrap <= 36 B/step", boot["bytes"] / boot["steps"] <= 36,
         f"{boot['bytes'] / boot['steps']:.2f} B/step"),
        ("replay >= asmq train", replay >= train, f"{replay / train:.2f}x"),
    ]
    print("targets:")
    for name, ok, value in checks:
        print(f"  {'met' if ok else 'MISSED':<7}{name}: {value}")


if __name__ == "__main__":
    main()
