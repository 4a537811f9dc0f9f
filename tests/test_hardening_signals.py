"""Signals sent to the `avss` command at any moment of its start-up, while it imports JAX (before
`cli.main` runs), and during its work: every run exits 130 (SIGINT) or 143 (SIGTERM) with one
line on stderr, no traceback and no "Exception ignored", and an earlier output folder is left
as it was. The first signal decides; later ones are ignored (avss_jax/_signals.py)."""

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from helpers import file_tree

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OPEN = os.path.join(REPO, "configs", "open_loop.toml")
ENTRY = os.path.join(REPO, "avss_jax", "_signals.py")
# the console script itself: `shutil.which` may find a wrapper (a pyenv shim is a bash script)
AVSS = os.path.join(os.path.dirname(sys.executable), "avss")
if not os.path.isfile(AVSS):
    AVSS = shutil.which("avss")
PAPER = os.path.join(REPO, "configs", "paper.toml")
SHORT = ["--set", "sim.t_final=0.2", "--set", "ensemble.n=0"]
# The signalled runs: the paper's ten controllers, compiled afresh (no compilation cache, no
# stored programs), so that every run outlasts its signal on any machine; a warm open-loop run
# ends within 3 s. The start-up (importing JAX, reading the config) is the same.
SIGNALLED = ["run", PAPER, *SHORT]
COLD = dict(os.environ, AVSS_JAX_CACHE="0")
LINE = {signal.SIGINT: "avss: interrupted", signal.SIGTERM: "avss: terminated (SIGTERM)"}


def _interpreter_start() -> float:
    """Seconds for this Python to start and exit doing nothing: before that, no line of avss has
    run and Python's own default handlers act."""
    best = float("inf")
    for _ in range(2):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "pass"], check=True)
        best = min(best, time.perf_counter() - t0)
    return best


def _signalled(cmd, plan, timeout=120):
    """Start `cmd` (without caches), send each `(seconds after the start, signal)` of `plan`;
    returns `(returncode, stderr)`."""
    p = subprocess.Popen(
        cmd, cwd=REPO, env=COLD, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    t0 = time.perf_counter()
    for at, sig in plan:
        time.sleep(max(0.0, at - (time.perf_counter() - t0)))
        if p.poll() is None:
            p.send_signal(sig)
    _, err = p.communicate(timeout=timeout)
    return p.returncode, err


def _one_line(err, sig):
    assert "Traceback" not in err and "Exception ignored" not in err, err[-3000:]
    lines = err.strip().splitlines()
    assert lines and lines[-1] == LINE[sig], err[-3000:]
    assert sum(line.startswith("avss:") for line in lines) == 1, err[-3000:]


@pytest.fixture(scope="module")
def earlier(tmp_path_factory):
    """A complete earlier output of `avss run` (the open loop), and its digest."""
    parent = tmp_path_factory.mktemp("signals")
    out = parent / "out"
    r = subprocess.run(
        [AVSS, "run", OPEN, "--out", str(out), *SHORT], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return parent, out, file_tree(out)


def test_signals_across_start_up(earlier):
    """Ten moments over the first 3 s (after the interpreter's own start), SIGINT and SIGTERM in
    turn: imports of JAX, the config, the compile, the run."""
    parent, out, before = earlier
    base = _interpreter_start()
    for i, at in enumerate([0.1 + 2.9 * k / 9 for k in range(10)]):
        sig = (signal.SIGINT, signal.SIGTERM)[i % 2]
        code, err = _signalled([AVSS, *SIGNALLED, "--out", str(out)], [(base + at, sig)])
        assert code == 128 + sig, (at, sig, code, err[-3000:])
        _one_line(err, sig)
        assert file_tree(out) == before, at
        assert sorted(os.listdir(parent)) == ["out"], (at, os.listdir(parent))


def test_sigterm_then_sigint_exits_143(earlier):
    """The first signal decides the exit code; a SIGINT 20 ms later is ignored."""
    parent, out, before = earlier
    base = _interpreter_start()
    for at in (0.6, 1.5):
        plan = [(base + at, signal.SIGTERM), (base + at + 0.02, signal.SIGINT)]
        code, err = _signalled([AVSS, *SIGNALLED, "--out", str(out)], plan)
        assert code == 143, (at, code, err[-3000:])
        _one_line(err, signal.SIGTERM)
        assert file_tree(out) == before
        assert sorted(os.listdir(parent)) == ["out"]


def test_python_m_avss_jax_cli(earlier):
    """`python -m avss_jax.cli` gets the same handlers; a second SIGINT during the clean-up is
    ignored silently."""
    parent, out, before = earlier
    base = _interpreter_start()
    plan = [(base + 1.0, signal.SIGINT), (base + 1.003, signal.SIGINT)]
    code, err = _signalled([sys.executable, "-m", "avss_jax.cli", *SIGNALLED, "--out", str(out)], plan)
    assert code == 130, (code, err[-3000:])
    _one_line(err, signal.SIGINT)
    assert file_tree(out) == before


def test_signal_during_the_work(earlier):
    """Once the run has its temporary folder (compiling and running the controllers): SIGTERM,
    and a SIGINT 5 ms later, exit 143; the temporary folder is removed."""
    parent, out, before = earlier
    p = subprocess.Popen(
        [AVSS, *SIGNALLED, "--out", str(out)],
        cwd=REPO,
        env=COLD,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while not any(n.startswith(f".avss-tmp-{p.pid}-") for n in os.listdir(parent)):
        assert p.poll() is None and time.time() < deadline, p.communicate()[1][-3000:]
        time.sleep(0.01)
    p.send_signal(signal.SIGTERM)
    time.sleep(0.005)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 143, (p.returncode, err[-3000:])
    _one_line(err, signal.SIGTERM)
    assert file_tree(out) == before
    assert sorted(os.listdir(parent)) == ["out"]


# -- the handler itself, without JAX or the package (the module loaded by its path) -------------

_PRELUDE = f"""
import importlib.util, os, signal, subprocess, sys, time
s = importlib.util.spec_from_file_location("avss_entry", {ENTRY!r})
e = importlib.util.module_from_spec(s); s.loader.exec_module(e)
"""


def _script(body, *args):
    return subprocess.run(
        [sys.executable, "-c", _PRELUDE + body, *args], capture_output=True, text=True, timeout=60
    )


def test_handler_inside_a_gc_callback():
    """A signal handled inside a gc callback (where a raised exception is swallowed: "Exception
    ignored in ...", and the program went on) ends the process."""
    r = _script(
        """
import gc
def cb(phase, info):
    if phase == "start":
        os.kill(os.getpid(), signal.SIGTERM)
        sum(range(1000))  # the handler runs between these bytecodes
gc.callbacks.append(cb)
e.install()
gc.collect()
print("went on", flush=True)
"""
    )
    assert r.returncode == 143, (r.returncode, r.stderr)
    assert r.stderr == "avss: terminated (SIGTERM)\n" and "went on" not in r.stdout, (r.stdout, r.stderr)


def test_the_first_signal_to_arrive_decides():
    """A SIGTERM and a SIGINT 5 ms later, both while the main thread is inside one long C call
    (as in a compile): CPython runs SIGINT's handler first (pending handlers go by signal
    number), yet the exit is SIGTERM's, the first to arrive."""
    r = _script(
        """
e.install()
pid = os.getpid()
subprocess.Popen(["sh", "-c", f"sleep 0.3; kill -TERM {pid}; sleep 0.005; kill -INT {pid}"])
sum(range(3 * 10**8))  # one C call: no handler runs until it returns
print("went on", flush=True)
"""
    )
    assert r.returncode == 143, (r.returncode, r.stderr)
    assert r.stderr == "avss: terminated (SIGTERM)\n" and "went on" not in r.stdout, (r.stdout, r.stderr)


def test_handler_cleans_up_once_ignoring_later_signals(tmp_path):
    """The clean-ups run once, with later signals (during them) ignored; children are killed."""
    folder = tmp_path / "tmp"
    r = _script(
        """
folder = sys.argv[1]
os.makedirs(folder)
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
with open(folder + ".pid", "w") as f:
    f.write(str(child.pid))
def clean():
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGINT):
        os.kill(os.getpid(), s)
    time.sleep(0.05)
    os.rmdir(folder)
    print("cleaned", flush=True)
e.register(clean)
e.install()
os.kill(os.getpid(), signal.SIGINT)
time.sleep(30)
""",
        str(folder),
    )
    assert r.returncode == 130, (r.returncode, r.stderr)
    assert r.stderr == "avss: interrupted\n" and r.stdout == "cleaned\n", (r.stdout, r.stderr)
    assert not folder.exists()
    pid = int((tmp_path / "tmp.pid").read_text())
    for _ in range(100):  # killed (a zombie until init reaps it)
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    break
        except FileNotFoundError:
            break
        time.sleep(0.05)
    else:
        raise AssertionError("the child process is still running")


def test_ignored_signals_stay_ignored():
    """A signal the parent ignored (`nohup`: SIGHUP) is left ignored."""
    r = _script(
        """
signal.signal(signal.SIGHUP, signal.SIG_IGN)
e.install()
os.kill(os.getpid(), signal.SIGHUP)
time.sleep(0.05)
print(signal.getsignal(signal.SIGHUP) is signal.SIG_IGN, signal.getsignal(signal.SIGINT) is e._handler)
"""
    )
    assert r.returncode == 0 and r.stdout.split() == ["True", "True"], (r.stdout, r.stderr)
