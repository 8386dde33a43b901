"""The look-ahead's worker pool (``parallel.run_tasks``): no lock held by another thread when the
workers are forked can hang them, and the forked run gives the serial numbers."""
import subprocess
import sys
import textwrap

import pytest

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]

# A planned run's look-ahead (its candidate simulations on 2 forked workers) while other threads are
# alive: BLAS matrix products in a loop, a Dask client (its event-loop threads), and threads printing
# to sys.stdout and sys.stderr and logging without pause, so that their locks are as likely as not
# held at a fork — held for ever in the worker, where no thread will release them. A worker that
# flushed the inherited streams or ran the interpreter's exit would wait on them.
CODE = textwrap.dedent("""
    import io, logging, os, sys, threading, time
    import numpy as np
    from ergoplan.problem import parse_problem
    from ergoplan.sim import simulate

    problem = parse_problem(sys.argv[1], "tiny.toml")
    kw = dict(schedule="planned", steps=400, agents=2, progress=False)
    options = {"rollout_offsets": (0, 20, 60)}
    serial = simulate(problem, schedule_options={"rollout_workers": 1, **options}, **kw)

    def blas():
        a = np.random.default_rng(0).normal(size=(200, 200))
        while True:
            a = np.tanh(a @ a.T / 200.0)

    out = os.dup(1)
    r, w = os.pipe()
    chatter = io.TextIOWrapper(io.BufferedWriter(io.FileIO(w, "w"), buffer_size=64), write_through=True)
    sys.stdout = sys.stderr = chatter
    logging.basicConfig(stream=chatter, level=logging.INFO)

    def drain():
        while os.read(r, 1 << 16):
            pass

    def chat():
        while True:
            print("x" * 200)
            logging.getLogger("chat").info("y" * 200)

    from distributed import Client, LocalCluster
    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0")
    client = Client(cluster)
    for target in (blas, drain, chat, chat):
        threading.Thread(target=target, daemon=True).start()
    time.sleep(0.5)
    forked = simulate(problem, schedule_options={"rollout_workers": 2, **options}, **kw)
    a, b = serial.summary(), forked.summary()
    same = all(a[k] == b[k] for k in ("V_integral", "V_final", "plan_rollout_predicted", "plan_rollout_choices",
                                       "plan_rollout_runs", "plan_rollout_steps"))
    os.write(out, f"{threading.active_count() > 5} {b['plan_rollout_workers']} {same}\\n".encode())
    os._exit(0)
""")


@pytest.mark.early
@pytest.mark.parametrize("blas_threads, workers", [("1", "2"), ("2", "1")])
def test_look_ahead_on_forked_workers_with_other_threads_alive_does_not_hang(blas_threads, workers):
    """With one BLAS thread (as the executable runs) the look-ahead forks its 2 workers beside the other
    threads; with a pool of two, OpenBLAS's own fork handler could wait for ever on the BLAS thread's call
    (seen: 1 fork in ~4), so the look-ahead runs serially there — the same numbers either way."""
    import os

    from conftest import TINY_TOML

    env = {**os.environ, "OPENBLAS_NUM_THREADS": blas_threads}
    done = subprocess.run([sys.executable, "-c", CODE, TINY_TOML], capture_output=True, text=True,
                          cwd=ROOT, timeout=240, env=env)
    assert (done.returncode, done.stdout.split()) == (0, ["True", workers, "True"]), done.stderr[-2000:]


def test_run_tasks_raises_a_task_error_and_leaves_no_worker():
    code = textwrap.dedent("""
        import multiprocessing as mp
        from ergoplan.parallel import run_tasks

        def bad():
            raise ValueError("task 1 failed")

        try:
            run_tasks([lambda: 1, bad, lambda: 3], 2)
        except ValueError as exc:
            print(exc)
        print(run_tasks([lambda i=i: i * i for i in range(9)], 3), mp.active_children())
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert done.stdout.splitlines() == ["task 1 failed", "[0, 1, 4, 9, 16, 25, 36, 49, 64] []"]
