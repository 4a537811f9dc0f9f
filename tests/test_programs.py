"""`avss run`'s compiled programs on disk and its figure workers (commands that answer in
seconds): a program loaded by another process computes the same bits as `eqx.filter_jit`, a
changed static value is another program, an unreadable entry is compiled again, figures drawn by
the workers are the pixels drawn in-process."""

import hashlib
import os
import pickle
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

from avss_jax import cli
from avss_jax.cli.common import read_config
from avss_jax.cli.figure_workers import MIN_AXES, FigureWorkers
from avss_jax.cli.programs import Programs
from avss_jax.sim.experiment import evaluate, evaluate_jit

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
AVSS = shutil.which("avss") or os.path.join(os.path.dirname(sys.executable), "avss")

SHORT = """
[road]
kind = "bump"
t_start = 0.02
[sim]
t_final = 0.06
[ensemble]
n = 2
[[controllers]]
name = "pid"
kind = "pid"
"""
# Five controllers, 3 + 2 * 5 = 13 axes: enough for `avss run` to draw with its figure workers.
# The NPC solves with LAPACK, whose kernels a loaded program must bind itself (else exit 139).
FIVE = (
    SHORT
    + "".join(f'[[controllers]]\nname = "pid{i}"\nkind = "pid"\nKp = {1.0 + i}\n' for i in range(2))
    + '[[controllers]]\nname = "passive"\nkind = "passive"\n'
    + f'[[controllers]]\nname = "npc"\nkind = "npc"\nmodel_file = "{ROOT}/models/rich"\n'
    + "horizon = 2\nn_iter = 1\n"
)


def _scenario(tmp_path, text=SHORT, sets=()):
    path = tmp_path / "c.toml"
    path.write_text(text)
    cfg, scen = read_config(str(path), list(sets), scenario=True)
    ctrl = scen.controllers["pid"]
    return (scen.plant, scen.road, ctrl, scen.reference, scen.sim, scen.metrics)


def _same(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_entry_is_bit_identical_reloaded_and_keyed_on_static_values(tmp_path):
    folder = str(tmp_path / "programs")
    args = _scenario(tmp_path)
    ref = evaluate_jit(*args)
    first = Programs(folder)
    _same(first.call(evaluate, *args), ref)
    assert (first.compiled, first.loaded) == (1, 0)
    (entry,) = os.listdir(folder)
    # another instance (what the next process does) loads the entry instead of compiling
    second = Programs(folder)
    _same(second.call(evaluate, *args), ref)
    assert (second.compiled, second.loaded) == (0, 1)
    # a new array value is an input of the same program; the result is filter_jit's for it
    other = _scenario(tmp_path, sets=["plant.ms=320.0"])
    _same(second.call(evaluate, *other), evaluate_jit(*other))
    assert (second.compiled, second.loaded, second.reused) == (0, 1, 1)
    # a static value (the number of steps) is another program, with its own entry
    longer = _scenario(tmp_path, sets=["sim.t_final=0.07"])
    _same(second.call(evaluate, *longer), evaluate_jit(*longer))
    assert second.compiled == 1 and len(os.listdir(folder)) == 2
    # prefetching reads the entry in a thread; the call then uses it
    third = Programs(folder)
    third.prefetch(evaluate, *args)
    _same(third.call(evaluate, *args), ref)
    assert (third.compiled, third.loaded) == (0, 1)
    third.close()
    # an entry that cannot be read is compiled again and rewritten
    with open(os.path.join(folder, entry), "wb") as f:
        f.write(b"not a program")
    fourth = Programs(folder)
    _same(fourth.call(evaluate, *args), ref)
    assert (fourth.compiled, fourth.loaded) == (1, 0)
    with open(os.path.join(folder, entry), "rb") as f:
        assert len(pickle.load(f)) == 5  # whole again
    assert not [n for n in os.listdir(folder) if n.endswith(".tmp")]


def test_closure_is_compiled_without_an_entry(tmp_path):
    folder = str(tmp_path / "programs")
    scale = np.float64(3.0)

    def f(x):
        return x * scale

    p = Programs(folder)
    np.testing.assert_array_equal(p.call(f, np.arange(3.0)), np.arange(3.0) * 3.0)
    assert p.compiled == 1 and not os.path.exists(folder)


def test_failed_figure_worker_is_an_error(tmp_path):
    w = FigureWorkers(1)
    w.submit(("no_such_figure", (), 1.0))
    with pytest.raises(RuntimeError, match="figure worker failed.*no_such_figure"):
        w.finish()
    idle = FigureWorkers(2)  # a run that fails before its figures: the workers are ended
    procs = list(idle.procs)
    idle.close()
    assert all(p.poll() is not None for p in procs)


def _digests(out):
    names = ["metrics.json", "trajectories.npz", "table4.md"]
    names += [os.path.join("figures", n) for n in sorted(os.listdir(os.path.join(out, "figures")))]
    digests = {}
    for n in names:
        with open(os.path.join(out, n), "rb") as f:
            digests[n] = hashlib.sha256(f.read()).hexdigest()
    return digests


@pytest.mark.skipif(not os.path.exists(AVSS), reason="the avss script is not installed")
def test_avss_run_warm_is_the_in_process_run(tmp_path, capsys):
    """The `avss` command, cold then warm (programs from disk, figures by the workers), writes
    the bytes that `cli.main` writes in this process (filter_jit, figures drawn here)."""
    cfg = tmp_path / "five.toml"
    cfg.write_text(FIVE)
    assert 3 + 2 * 5 >= MIN_AXES
    assert cli.main(["run", str(cfg), "--out", str(tmp_path / "here")]) == 0
    want = _digests(tmp_path / "here")
    assert len(want) == 3 + 4 + 5  # road, travel, control and (with the ensemble) chaos; 5 travels
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_FLAGS", "AVSS_", "JAX_"))}
    env.update(XDG_CACHE_HOME=str(tmp_path / "cache"), AVSS_HOST_DEVICES="1")
    lines = []
    for run in ("cold", "warm"):
        out = tmp_path / run
        r = subprocess.run(
            [AVSS, "run", str(cfg), "--out", str(out)], cwd=ROOT, env=env, capture_output=True, text=True
        )
        assert r.returncode == 0, r.stderr
        lines.append([x for x in r.stdout.splitlines() if "programs:" in x][0])
        assert _digests(out) == want, run
    # cold: evaluate and the ensemble's members for pid, passive and npc, and step_metrics
    assert "0 loaded, 7 compiled" in lines[0], lines[0]
    assert "7 loaded, 0 compiled" in lines[1], lines[1]
