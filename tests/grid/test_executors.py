"""Both executors: a task that hangs past the time limit, dies or raises fails alone, as a TaskFailure
naming its last stage; the other tasks' results come back, and the executor goes on after losing workers."""

from __future__ import annotations

import os

import pytest

from capo.grid.executors import LocalExecutor, TaskFailure, make_executor


@pytest.fixture(params=["local", "ray"])
def executor(request, hostile_site, monkeypatch):
    monkeypatch.syspath_prepend(str(hostile_site))  # spawned local workers inherit sys.path
    if request.param == "ray":
        pytest.importorskip("ray")
        monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(hostile_site),
                                                                      os.environ.get("PYTHONPATH")) if p))
    ex = make_executor(request.param, 2)
    try:
        yield request.param, ex
    finally:
        ex.close()


def test_hung_dying_and_raising_tasks_fail_alone(executor):
    from capo_hostile_plugins import tasks

    kind, ex = executor
    items = [(tasks.hang, "train"), (tasks.square, 3), (tasks.die, "eval"), (tasks.fail, "collect"),
             (tasks.square, 4), (tasks.episodes, 3)]
    progress: list[int] = []
    outcomes = dict(ex.map_unordered(tasks.run, items, limit_s=3.0, on_progress=progress.append))
    assert sorted(outcomes) == list(range(len(items)))
    assert outcomes[1] == 9 and outcomes[4] == 16 and outcomes[5] == 3
    assert progress == [1, 1, 1]

    hung, died, raised = outcomes[0], outcomes[2], outcomes[3]
    assert isinstance(hung, TaskFailure) and hung.reason == "timeout" and hung.stage == "train"
    assert "time limit of 3 s" in hung.message and "cell_timeout_s" in hung.message
    assert isinstance(died, TaskFailure) and died.reason == "died" and died.stage == "eval"
    assert "lost its" in died.message and "worker process" in died.message
    if kind == "local":
        assert "SIGKILL" in died.message
    assert isinstance(raised, TaskFailure) and raised.reason == "raised" and raised.stage == "collect"
    assert "RuntimeError: failed in collect" in raised.message and "Traceback" in raised.detail

    # The killed and the dead workers were replaced: the next tasks run.
    assert dict(ex.map_unordered(tasks.run, [(tasks.square, 5), (tasks.square, 6)], limit_s=3.0)) == {0: 25, 1: 36}


def test_without_a_limit_a_slow_task_is_waited_for(hostile_site, monkeypatch):
    import time

    monkeypatch.syspath_prepend(str(hostile_site))
    from capo_hostile_plugins import tasks

    ex = LocalExecutor(1)
    try:
        assert dict(ex.map_unordered(tasks.run, [(time.sleep, 1.5), (tasks.square, 2)])) == {0: None, 1: 4}
    finally:
        ex.close()


def test_in_process_executor_reports_a_raising_task(hostile_site, monkeypatch):
    monkeypatch.syspath_prepend(str(hostile_site))
    from capo_hostile_plugins import tasks

    ex = LocalExecutor(0)
    progress: list[int] = []
    outcomes = dict(ex.map_unordered(tasks.run, [(tasks.fail, "eval"), (tasks.episodes, 2)],
                                     on_progress=progress.append))
    assert outcomes[1] == 2 and progress == [1, 1]
    assert isinstance(outcomes[0], TaskFailure) and outcomes[0].stage == "eval"
    with pytest.raises(ValueError, match="workers must be >= 0"):
        LocalExecutor(-1)
