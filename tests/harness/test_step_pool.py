"""`lungbench.harness.run.step_pool`: a study's steps on worker processes give the values, the run
log and the warnings of running them one after another, in the jobs' order."""
import pytest

from lungbench.contract.method import WARNING_SINK
from lungbench.core.errors import UserError
from lungbench.harness.run.runner import current_session, session
from lungbench.harness.run.step_pool import run_steps, worker_count


def square_noting(k: int, word: str) -> dict:
    """A step that notes a run and a warning, as a method's cached step does."""
    current_session().note({"label": f"run {k}", "status": "ok"})
    sink = WARNING_SINK.get()
    if sink is not None:
        sink("m", f"mesh{k}", word)
    return {"k": k, "square": k * k}


def moves_the_bar(k: int, progress=None) -> int:
    progress.set_postfix_str(f"job {k}", refresh=True)
    progress.update(k)
    return k


def fails_on_three(k: int) -> int:
    if k == 3:
        raise UserError("job 3: the input is wrong (fix it)")
    return k


class Bar:
    def __init__(self):
        self.n = 0

    def update(self, k):
        self.n += k


def _run(workers):
    said = []
    token = WARNING_SINK.set(lambda method, mesh, words: said.append((method, mesh, words)))
    try:
        with session() as s:
            s.study = "demo"
            bar = Bar()
            jobs = [(k, f"w{k}") for k in range(5)]
            values = run_steps(square_noting, jobs, workers, bar, ticks=[2] * 5, costs=[0, 0, 0, 0, 9])
            return values, [(r["label"], r["study"]) for r in s.runs], said, bar.n
    finally:
        WARNING_SINK.reset(token)


def test_two_workers_give_what_one_gives_in_the_jobs_order():
    inline, pooled = _run(1), _run(2)
    assert inline == pooled
    values, runs, said, ticks = pooled
    assert [v["square"] for v in values] == [0, 1, 4, 9, 16]  # the dearest ran first; the order is the jobs'
    assert runs == [(f"run {k}", "demo") for k in range(5)]  # noted in the parent's session, the study kept
    assert said == [("m", f"mesh{k}", f"w{k}") for k in range(5)]
    assert ticks == 10


def test_a_child_s_error_is_raised_here():
    with pytest.raises(UserError, match="job 3: the input is wrong"):
        run_steps(fails_on_three, [(k,) for k in range(5)], workers=2)


def test_worker_count():
    assert worker_count(1, 10) == 1
    assert worker_count(8, 3) == 3  # no more workers than jobs
    assert worker_count(0, 1000) >= 1  # one per core
    assert worker_count(4, 0) == 1
    with pytest.raises(UserError, match="workers = -1"):
        worker_count(-1, 5)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_step_that_moves_the_bar_moves_this_process_s_bar(workers):
    class Named(Bar):
        def __init__(self):
            super().__init__()
            self.texts = []

        def set_postfix_str(self, text, refresh=True):
            self.texts.append(text)

    bar = Named()
    assert run_steps(moves_the_bar, [(k,) for k in range(1, 5)], workers, bar, forward_progress=True) == [1, 2, 3, 4]
    assert bar.n == 10 and sorted(bar.texts) == ["job 1", "job 2", "job 3", "job 4"]
