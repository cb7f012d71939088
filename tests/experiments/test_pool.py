"""The pool of independent runs shared by idmpc sweep and idmpc report."""

import math
import os

import pytest

from idmpc.experiments.pool import run_tasks


def _collect(fn, tasks, **kw):
    done, errors = {}, {}
    run_tasks(fn, tasks, lambda i, r: done.__setitem__(i, r), on_error=lambda i, e: errors.__setitem__(i, e), **kw)
    return done, errors


def test_one_worker_runs_the_tasks_here_in_order():
    order = []
    run_tasks(math.factorial, [(3,), (4,), (5,)], lambda i, r: order.append((i, r)), workers=1)
    assert order == [(0, 6), (1, 24), (2, 120)]
    done, _ = _collect(os.getpid, [(), ()], workers=1)
    assert set(done.values()) == {os.getpid()}


def test_worker_processes_give_every_result_and_report_the_failed_task():
    done, errors = _collect(math.factorial, [(3,), (-1,), (5,), (6,)], workers=2)
    assert done == {0: 6, 2: 120, 3: 720}
    assert list(errors) == [1] and "negative" in str(errors[1])
    pids, _ = _collect(os.getpid, [()] * 4, workers=2)
    assert os.getpid() not in pids.values() and len(pids) == 4


def test_without_on_error_a_failed_task_raises():
    with pytest.raises(ValueError, match="negative"):
        run_tasks(math.factorial, [(-1,), (2,)], lambda i, r: None, workers=1)
    with pytest.raises(ValueError, match="negative"):
        run_tasks(math.factorial, [(-1,), (2,)], lambda i, r: None, workers=2)


@pytest.mark.parametrize("kw, message", [({"workers": 0}, "workers must be an integer >= 1, got 0"),
                                         ({"workers": 1.5}, "workers must be an integer >= 1, got 1.5"),
                                         ({"keys": ["a"]}, "1 keys for 2 tasks")])
def test_bad_arguments_name_the_problem(kw, message):
    with pytest.raises(ValueError, match=message):
        run_tasks(math.factorial, [(1,), (2,)], lambda i, r: None, **kw)
