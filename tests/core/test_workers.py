from packbench._workers import TaskFailure, run_tasks


def _collect(tasks, **kw):
    out = {}
    run_tasks("worker_tasks:misbehave", tasks, lambda k, r: out.__setitem__(k, r), **kw)
    return out


def test_run_tasks__crash_hang_and_error_cost_one_task_each():
    tasks = [(0, ("ok", 0)), (1, ("crash", 1)), (2, ("ok", 2)), (3, ("hang", 3)), (4, ("raise", 4)), (5, ("ok", 5))]
    out = _collect(tasks, workers=2, timeout_s=5.0)
    assert {k: out[k] for k in (0, 2, 5)} == {0: 0, 2: 2, 5: 5}
    assert isinstance(out[1], TaskFailure) and out[1].kind == "crash" and "died" in out[1].reason
    assert isinstance(out[3], TaskFailure) and out[3].kind == "timeout"
    assert isinstance(out[4], TaskFailure) and out[4].kind == "error" and "bad input 4" in out[4].reason


def test_run_tasks__in_process_mode_reports_errors():
    out = {}
    run_tasks("worker_tasks:square", [(i, (i,)) for i in range(4)], lambda k, r: out.__setitem__(k, r), workers=0)
    assert out == {0: 0, 1: 1, 2: 4, 3: 9}
    out = _collect([(0, ("raise", 0))], workers=0)
    assert isinstance(out[0], TaskFailure) and out[0].kind == "error"
