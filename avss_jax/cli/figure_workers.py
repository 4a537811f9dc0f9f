"""`avss run`'s figures drawn in worker processes, so that a command answers in seconds.

Importing matplotlib and drawing each axes are a large share of a warm `avss run` of a config
with many figures (the paper config's twelve) when the command's own process does them after the
computation. `FigureWorkers(n)` starts `n` Python processes; each imports
`avss_jax.cli.plotting` (matplotlib and NumPy, not JAX: `avss_jax` and `avss_jax.cli` import the
standard library only) while the command computes. The
command `submit`s each controller's figure as soon as that controller has run, so the drawing
overlaps the next controllers' work, then the figures of all of them, and `finish` waits. A job
goes to the worker with the least work queued (counted in axes). The pixels are those of the
same functions in the command's own process (tested). A worker that fails is an error of the
command, named by the worker's last line of stderr; `close()` ends the workers (a command that
failed before its figures).

Used by the `avss` command (`_runtime.is_cli()`) when a run has at least `MIN_AXES` axes: a
worker's start (a fresh interpreter importing matplotlib) costs more CPU than drawing a few axes
in the command's process, so workers pay off for the paper's twelve figures (21 axes), not for
the open loop's four (five axes). Smaller runs draw in the command's process, with matplotlib
imported by a thread beside the JAX work, and so does `cli.main([...])` called from Python.
"""

from __future__ import annotations

import pickle
import queue
import subprocess
import sys
import tempfile
import threading

MIN_AXES = 12
_BOOT = "from avss_jax.cli.plotting import serve; serve()"


class FigureWorkers:
    """`n` figure processes (module docstring)."""

    def __init__(self, n: int):
        self.procs, self.queues, self.writers, self.load = [], [], [], []
        try:
            for _ in range(max(1, n)):
                # stderr to a file, not a pipe: a worker that writes much to it cannot block
                err = tempfile.TemporaryFile()
                p = subprocess.Popen(
                    [sys.executable, "-c", _BOOT],
                    stdin=subprocess.PIPE,
                    stdout=subprocess.DEVNULL,
                    stderr=err,
                )
                p.err = err
                q: queue.Queue = queue.Queue()
                # A job is ~100 kB, more than a pipe holds: a thread per worker feeds it, so that
                # the command never waits for a worker that is still importing matplotlib.
                th = threading.Thread(target=_feed, args=(p, q), daemon=True)
                th.start()
                self.procs.append(p)
                self.queues.append(q)
                self.writers.append(th)
                self.load.append(0.0)
        except OSError:  # no process could be started: `finish` draws in this process
            self.close()
        self._local: list = []

    def submit(self, job) -> None:
        if not self.procs:
            self._local.append(job)
            return
        i = self.load.index(min(self.load))
        self.load[i] += job[2]
        self.queues[i].put(job)

    def finish(self) -> None:
        """Wait for every submitted figure; raises `RuntimeError` if a worker failed."""
        if not self.procs:
            from .plotting import draw  # matplotlib, imported only to draw

            draw(self._local)
            return
        try:
            for q in self.queues:
                q.put(None)
            for th in self.writers:
                th.join()
            for p in self.procs:
                if p.wait() != 0:
                    p.err.seek(0)
                    err = p.err.read().decode(errors="replace").strip()
                    last = err.splitlines()[-1] if err else "no message"
                    raise RuntimeError(f"a figure worker failed (exit {p.returncode}): {last}")
        finally:
            self.close()

    def close(self) -> None:
        for q in self.queues:  # ends the feeding threads
            q.put(None)
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()
            for f in (p.stdin, p.err):
                if f is not None and not f.closed:
                    try:
                        f.close()
                    except OSError:
                        pass
        self.procs, self.queues = [], []


def _feed(p, q) -> None:
    """Pickle the jobs of queue `q` to worker `p`'s stdin until `None`, then close it."""
    try:
        while (job := q.get()) is not None:
            pickle.dump(job, p.stdin, protocol=4)
            p.stdin.flush()
        p.stdin.close()
    except (OSError, ValueError):  # the worker died (`finish` reports its exit) or was closed
        pass
