"""The README's two set-up commands are the contract with users and with CI."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def setup_commands():
    lines = (ROOT / "README.md").read_text().splitlines()
    commands = [line.strip() for line in lines[:12] if line.startswith("    ")]
    assert len(commands) == 2, commands
    return commands


def test_ci_runs_the_readme_test_command():
    """Each part of the README's test command is a line of its own in .ci/run, where
    `set -e` stops at the first that fails (on one line joined by `&&` a failed install
    would not stop it)."""
    _, test_command = setup_commands()
    assert "pytest" in test_command
    ci = (ROOT / ".ci" / "run").read_text()
    assert "set -euo pipefail" in ci
    lines = [line.strip() for line in ci.splitlines()]
    for part in test_command.split("&&"):
        assert any(line.startswith(part.strip()) for line in lines), part
    assert not any("&&" in line for line in lines if not line.startswith("#"))


def test_readme_main_command_names_real_flags():
    from asmq.services.cli import build_parser

    run_command, _ = setup_commands()
    args = run_command.split("&&", 1)[1].split()
    assert args[0] == "asmq"
    parsed = build_parser().parse_args(args[1:])
    assert parsed.command == "run" and parsed.algo == "asm-bootstrap"


def test_a_run_from_start_to_finish_names_real_commands():
    """Each `asmq` line of the README's walk through a run parses as the CLI has it."""
    import shlex

    from asmq.services.cli import build_parser

    text = (ROOT / "README.md").read_text()
    section = text.split("## A run, from start to finish\n", 1)[1].split("\n\n", 1)[0]
    lines = [line.split("#", 1)[0].strip() for line in section.splitlines()]
    commands = [shlex.split(line) for line in lines if line.startswith("asmq ")]
    assert {args[1] for args in commands} >= {"run", "verify", "watch", "replay", "figures",
                                              "export"}
    for args in commands:
        assert build_parser(args[1]).parse_args(args[1:]).command == args[1], args


def test_readme_python_example_runs(capsys):
    text = (ROOT / "README.md").read_text()
    block = text.split("```python\n", 1)[1].split("```", 1)[0]
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)
    assert namespace["optimal_actions"](namespace["env"].tasks, (0, 0, 0, 0, 0)) == {0, 3}
    assert len(capsys.readouterr().out.splitlines()) == 20


def test_nothing_in_the_repository_cites_an_issue_by_number():
    """A clone has no issue tracker: code, benchmarks and docs say what a change is for,
    not the word and a number (an upstream project's issue is cited as owner/repo#N, with
    its link)."""
    import re
    import subprocess

    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    cited = re.compile(r"\bissues?\s+#?\d+", re.IGNORECASE)
    found = []
    for name in files:
        path = ROOT / name
        if path.suffix not in (".py", ".md", ".toml", ".yaml", ".yml", ".txt", ".proto", ""):
            continue
        try:
            text = path.read_text()
        except (UnicodeDecodeError, OSError):
            continue
        found += [f"{name}:{text.count(chr(10), 0, m.start()) + 1}: {m.group()}"
                  for m in cited.finditer(text)]
    assert not found, found


def test_the_readme_promise_is_the_one_its_benchmark_checks():
    """benchmarks/readme_promise.py runs the README's main command on every world the
    promise names and checks the bound the README states: change one, change the other."""
    import importlib.util

    path = ROOT / "benchmarks" / "readme_promise.py"
    spec = importlib.util.spec_from_file_location("readme_promise", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    run_command, _ = setup_commands()
    assert " ".join(bench.COMMAND) == run_command.split("&&", 1)[1].strip()
    promise = " ".join((ROOT / "README.md").read_text().split("\n\n")[3].split())
    assert promise.startswith("It ends with every task done in each episode")
    assert f"within {bench.WITHIN * 100:g} % of T*" in promise
    worlds = {5: "five", 6: "six", 7: "seven"}[1 + len(bench.FRESH)]  # the default and the fresh
    assert f"on the {worlds} worlds `benchmarks/readme_promise.py` tries" in promise
    assert bench.DEFAULT == "0:0"
