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


def test_run_tasks__retries_a_crashed_task_but_not_one_that_raised(tmp_path):
    out = {}
    tasks = [(0, (str(tmp_path / "m0"), 0)), (1, (str(tmp_path / "m1"), 1))]
    run_tasks("worker_tasks:crash_once", [tasks[0]], out.__setitem__, workers=1)
    assert isinstance(out[0], TaskFailure) and out[0].kind == "crash" and out[0].attempts == 1
    retried = []
    run_tasks("worker_tasks:crash_once", [tasks[1]], out.__setitem__, workers=1, retries=2,
              on_retry=lambda k, f: retried.append((k, f.kind)))
    assert out[1] == 1 and retried == [(1, "crash")]
    run_tasks("worker_tasks:misbehave", [(2, ("raise", 2))], out.__setitem__, workers=1, retries=2,
              on_retry=lambda k, f: retried.append((k, f.kind)))
    assert out[2].kind == "error" and out[2].attempts == 1 and len(retried) == 1


def test_run_tasks__a_result_turned_into_a_failure_is_retried_up_to_the_limit():
    out, seen = {}, []
    run_tasks("worker_tasks:square", [(3, (3,))], out.__setitem__, workers=0, retries=2,
              failure_of=lambda k, r: TaskFailure(k, f"{r} too slow", "timeout") if r == 9 else None,
              on_retry=lambda k, f: seen.append(f.attempts))
    assert seen == [1, 2] and out[3].kind == "timeout" and out[3].attempts == 3 and out[3].reason == "9 too slow"


def test_run_tasks__the_init_value_is_every_task_s_first_argument():
    for workers in (0, 2):
        out = {}
        run_tasks("worker_tasks:add", [(i, (i,)) for i in range(3)], out.__setitem__, workers=workers,
                  init_path="worker_tasks:offset", init_args=(10,))
        assert out == {0: 10, 1: 11, 2: 12}, workers
