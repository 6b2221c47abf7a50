"""What `pip install asmq` gives: one top-level package holding the schemas, the services,
the .proto and the sample recording, and a working `asmq` without the source tree."""

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RERUN = Path(sys.executable).parent / "rerun"


def source_copy(dest: Path) -> Path:
    """The files a wheel is built from, copied (a build writes into its source folder)."""
    def ignore(folder, names):
        if Path(folder).name == "recordings":
            return [n for n in names if n != "sample.mcap"]
        return [n for n in names if n in (".git", "build", "dist", "__pycache__")
                or n.startswith(".venv") or n.endswith(".egg-info")]

    return Path(shutil.copytree(ROOT, dest / "src", ignore=ignore, symlinks=True))


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(out), str(source_copy(out))], check=True,
                   capture_output=True, timeout=300)
    (found,) = out.glob("asmq-*.whl")
    return found


def test_the_wheel_holds_one_top_level_package_with_its_data(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"asmq"}
    for needed in ("asmq/schemas/asmq_v1.proto", "asmq/schemas/asmq_v1_pb2.py",
                   "asmq/services/cli/__init__.py", "asmq/data/sample.mcap"):
        assert needed in names, needed
    sample = zipfile.ZipFile(wheel).read("asmq/data/sample.mcap")
    assert sample == (ROOT / "recordings" / "sample.mcap").read_bytes()  # the file, not a link


def test_the_installed_wheel_alone_replays_its_sample(wheel, tmp_path):
    """A fresh venv with only the wheel (its dependencies seen through a path file, the
    source tree nowhere on the path): `asmq replay` of the packaged sample verifies."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    site = Path(sysconfig.get_paths(vars={"base": str(venv), "platbase": str(venv)})["purelib"])
    # The dependencies of this environment, but not its editable asmq (a .pth line adds a
    # folder; it does not run the .pth files inside it, such as the editable finder).
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    python = venv / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q",
                    "--no-deps", str(wheel)], check=True, capture_output=True, timeout=300)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "ASMQ_PLUGINS")}
    where = subprocess.run([str(python), "-c", "import asmq; print(asmq.__file__)"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, check=True)
    assert where.stdout.startswith(str(venv)), where.stdout
    sample = subprocess.run(
        [str(python), "-c", "import importlib.resources as r; "
                            "print(r.files('asmq') / 'data' / 'sample.mcap')"],
        cwd=tmp_path, env=env, capture_output=True, text=True, check=True).stdout.strip()
    tables = subprocess.run([str(python), "-c", f"import asmq; run = asmq.open({sample!r}); "
                             "print(run.episodes.num_rows, run.steps(episodes=0).num_rows)"],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert tables.stdout.split() == ["54", "2000"], tables.stdout + tables.stderr
    out = tmp_path / "sample.rrd"
    replay = subprocess.run([str(venv / "bin" / "asmq"), "replay", sample, "-o", str(out)],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert replay.returncode == 0, replay.stderr
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(out)], capture_output=True,
                            text=True, timeout=300)
    assert verify.returncode == 0, verify.stdout + verify.stderr
