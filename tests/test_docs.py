"""docs/new-robot.md runs: its Python blocks, in order, in one namespace, as a user would copy them."""

import re
from pathlib import Path

import numpy as np

PAGE = Path(__file__).resolve().parents[1] / "docs" / "new-robot.md"


def _program() -> str:
    blocks = re.findall(r"```python\n(.*?)```", PAGE.read_text(), flags=re.S)
    assert len(blocks) >= 4, f"{PAGE.name}: expected its Python blocks, found {len(blocks)}"
    return "\n".join(blocks)


def test_new_robot_page_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the page saves its log to the working directory
    scope = {}
    exec(compile(_program(), str(PAGE), "exec"), scope)

    # the arm: the tool starts 7 cm from the moving target and ends within 5 mm of it after 1 s
    log = scope["log"]
    assert log.t[-1] > 0.99
    assert scope["error_start"] > 0.06
    assert scope["error_end"] < 5e-3
    assert (tmp_path / "run.npz").is_file()
    limit = scope["robot"].effort_limit
    assert np.all(np.abs(log.u_applied) <= limit + 1e-9)  # the plant saturated what the controller asked

    # the quadruped: standing on the floor after 0.2 s, not fallen through it nor collapsed
    q, v = scope["q_solo"], scope["v_solo"]
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(v))
    assert 0.8 * scope["q_stand"][2] < q[2] < scope["q_stand"][2] + 0.01
    assert np.abs(v).max() < 0.5
    capsys.readouterr()
