"""The README's examples run: its Python block as written, its commands with short durations."""

import re
import shlex
from pathlib import Path

import numpy as np
import pytest

from idmpc.cli import build_parser, main

README = Path(__file__).resolve().parents[1] / "README.md"


def _blocks(lang):
    return re.findall(rf"```{lang}\n(.*?)```", README.read_text(), flags=re.S)


@pytest.mark.slow
def test_python_quick_start_runs_and_swings_up(capsys):
    (code,) = _blocks("python")
    scope = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert np.abs(scope["log"].q[-1]).max() < 0.05  # upright after 10 s
    capsys.readouterr()


def _commands():
    cmds = []
    for block in _blocks("bash"):
        for line in block.splitlines():
            line = line.split("#")[0].strip()
            if line.startswith("idmpc "):
                cmds.append(shlex.split(line)[1:])
    return cmds


def test_readme_commands_exist_and_parse():
    cmds = _commands()
    assert {c[0] for c in cmds} >= {"swingup", "bench", "anymal", "report"}
    parser = build_parser()
    sub = {a.dest: a for a in parser._actions}["command"].choices
    for c in cmds:
        assert c[0] in sub, f"README command {c} has no subcommand"
        parser.parse_args(c)  # options as written are valid


def test_readme_swingup_command_runs_short(tmp_path, capsys):
    cmd = next(c for c in _commands() if c[:1] == ["swingup"] and "--simulator" in c)
    code = main(cmd + ["--duration", "0.05", "--out", str(tmp_path), "--no-progress"])
    assert code in (0, 1)  # 50 ms cannot swing up; the run itself must work
    assert any(tmp_path.glob("*.json"))
