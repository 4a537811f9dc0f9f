"""Hostile configs and output paths, through the `avss` command itself (a subprocess): a value of
the wrong type where a kind is looked up, integers too large for a float, nesting deeper than
Python's recursion limit, `--set` through a value that is not a table, a model file that is a
loop of symbolic links, keys and paths holding control characters, names too long for a file
name, and output folders that avss did not write. Each is refused with exit code 2 and one line
on stderr naming the key or the file, no traceback, and nothing of the user's removed."""

import os
import subprocess
import sys

import pytest
from helpers import file_tree

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OPEN = os.path.join(REPO, "configs", "open_loop.toml")
TINY = '[sim]\nt_final = 0.05\n[ensemble]\nn = 0\n[[controllers]]\nname = "open"\nkind = "none"\n'


def _avss(*args, cwd=None):
    cmd = [sys.executable, "-m", "avss_jax.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd or REPO, timeout=300)


def _refused(r, *needles):
    """The run exited 2 with exactly one line on stderr holding every needle; returns it."""
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert r.stderr.count("\n") == 1 and r.stderr.endswith("\n"), r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    line = r.stderr.strip()
    assert line.startswith("avss: error: "), line
    for n in needles:
        assert n in line, (n, line)
    return line


def _write(path, text):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)
    return str(path)


def _dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


# -- values of the wrong type where a kind is looked up ------------------------------------------


@pytest.mark.parametrize(
    "text, needle",
    [
        ('[[controllers]]\nname = "p"\nkind = ["pid"]\n', "controllers.p.kind: must be one of"),
        ('[[controllers]]\nname = "p"\nkind = {k = "pid"}\n', "controllers.p.kind: must be one of"),
        ('[road]\nkind = ["pid"]\n', "road.kind: must be one of"),
        ('[road]\nkind = {k = "pid"}\n', "road.kind: must be one of"),
    ],
    ids=["controller-list", "controller-table", "road-list", "road-table"],
)
def test_kind_that_is_not_a_string(tmp_path, text, needle):
    cfg = _write(tmp_path / "cfg" / "c.toml", "[sim]\nt_final = 0.05\n" + text)
    _refused(_avss("run", cfg, "--out", str(tmp_path / "o")), needle)
    assert sorted(os.listdir(tmp_path)) == ["cfg"]


# -- integers too large for a float --------------------------------------------------------------


@pytest.mark.parametrize(
    "text, sets",
    [
        ("[plant]\nms = " + "1" * 400 + "\n", []),
        ("[plant]\nms = 0x" + "f" * 5000 + "\n", []),  # TOML's hexadecimal: no limit on digits
        (TINY, ["--set", "plant.ms=" + "1" * 400]),
        (TINY, ["--set", "plant.ms=" + "1" * 5000]),  # over Python's 4300 digits for int("...")
    ],
    ids=["file-400-digits", "file-hex-5000-digits", "set-400-digits", "set-5000-digits"],
)
def test_integer_too_large_for_a_float(tmp_path, text, sets):
    cfg = _write(tmp_path / "cfg" / "c.toml", text)
    line = _refused(_avss("run", cfg, "--out", str(tmp_path / "o"), *sets), "plant.ms")
    assert len(line) < 300, line  # not the digits
    assert sorted(os.listdir(tmp_path)) == ["cfg"]


# -- nesting deeper than the recursion limit -----------------------------------------------------


@pytest.mark.parametrize(
    "text, sets, needle",
    [
        ("[sim]\nt_final = 0.05\nx = " + "[" * 3000 + "]" * 3000 + "\n", [], "c.toml: "),
        ("[sim]\nt_final = 0.05\nx = " + "{a = " * 3000 + "1" + "}" * 3000 + "\n", [], "c.toml: "),
        (TINY, ["--set", "plant.ms=" + "[" * 3000 + "]" * 3000], "--set plant.ms: "),
    ],
    ids=["file-array", "file-inline-table", "set-array"],
)
def test_nesting_too_deep(tmp_path, text, sets, needle):
    cfg = _write(tmp_path / "cfg" / "c.toml", text)
    _refused(_avss("run", cfg, "--out", str(tmp_path / "o"), *sets), needle, "nested more than")
    assert sorted(os.listdir(tmp_path)) == ["cfg"]


# -- --set through a value that is not a table ---------------------------------------------------


@pytest.mark.parametrize(
    "text, assignment, needle",
    [
        ("plant = 5\n", "plant.ms=300", "--set plant.ms: plant is not a table"),
        ("plant = [1, 2]\n", "plant.ms=300", "--set plant.ms: plant is not a table"),
        ('[controllers]\nname = "p"\nkind = "pid"\n', "controllers.p.kp=1.0", "--set controllers.p.kp: "),
        ("controllers = [1, 2]\n", "controllers.p.kp=1.0", "--set controllers.p.kp: controllers[0]"),
    ],
    ids=["section-int", "section-list", "controllers-table", "controllers-list-of-ints"],
)
def test_set_through_a_value_that_is_not_a_table(tmp_path, text, assignment, needle):
    cfg = _write(tmp_path / "cfg" / "c.toml", text + "[sim]\nt_final = 0.05\n")
    _refused(_avss("run", cfg, "--out", str(tmp_path / "o"), "--set", assignment), needle)
    assert sorted(os.listdir(tmp_path)) == ["cfg"]


# -- a model file that is a loop of symbolic links -----------------------------------------------


def test_model_file_symlink_loop(tmp_path):
    os.symlink("loop", tmp_path / "loop")
    cfg = _write(
        tmp_path / "nn.toml",
        '[sim]\nt_final = 0.05\n[[controllers]]\nname = "nn"\nkind = "nnfbl"\nmodel_file = "loop"\n',
    )
    _refused(_avss("run", cfg, "--out", str(tmp_path / "o")), "controllers.nn.model_file: ", "loop")
    assert sorted(os.listdir(tmp_path)) == ["loop", "nn.toml"]
    assert os.readlink(tmp_path / "loop") == "loop"


# -- one line means one line ---------------------------------------------------------------------


def test_control_characters_in_keys_and_paths_are_escaped(tmp_path):
    cfg = _write(tmp_path / "cfg" / "c.toml", TINY + '[plant]\n"m\\ns" = 1.0\n')
    _refused(_avss("run", cfg, "--out", str(tmp_path / "o")), "plant.m\\ns: unknown key")
    _refused(_avss("run", cfg, "--out", str(tmp_path / "o"), "--set", "plant.m\ns=1"), "plant.m\\ns")
    mine = tmp_path / "my\nresults"  # a user's folder, not written by avss
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    _refused(_avss("run", cfg, "--out", str(mine)), "my\\nresults: a non-empty folder")
    assert file_tree(mine) == {"notes.txt": b"mine"}
    assert sorted(os.listdir(tmp_path)) == ["cfg", "my\nresults"]


# -- names that become file names ----------------------------------------------------------------


@pytest.mark.parametrize(
    "name, needle",
    [
        ("c" * 300, "controllers[0].name: at most 244 bytes"),
        ("a/b", "controllers[0].name: expected an identifier"),
        ("a\\u0007b", "controllers[0].name: expected an identifier"),
    ],
    ids=["300-characters", "slash", "control-character"],
)
def test_controller_name_that_cannot_be_a_file_name(tmp_path, name, needle):
    cfg = _write(tmp_path / "cfg" / "c.toml", f'[sim]\nt_final = 0.05\n[[controllers]]\nname = "{name}"\n')
    _refused(_avss("run", cfg, "--out", str(tmp_path / "o")), needle)
    assert sorted(os.listdir(tmp_path)) == ["cfg"]


def test_out_component_too_long_for_a_file_name(tmp_path):
    cfg = _write(tmp_path / "cfg" / "c.toml", TINY)
    for out in (tmp_path / ("o" * 256), tmp_path / ("d" * 300) / "o"):
        _refused(_avss("run", cfg, "--out", str(out)), "path component of", "at most 255")
    assert sorted(os.listdir(tmp_path)) == ["cfg"]


# -- never remove what avss did not write --------------------------------------------------------


def test_folder_with_a_dot_avss_that_avss_did_not_write_is_refused(tmp_path):
    cfg = _write(tmp_path / "cfg" / "c.toml", TINY)
    proj = tmp_path / "proj"
    (proj / ".avss").mkdir(parents=True)  # a folder named like the marker
    (proj / ".avss" / "settings").write_text("mine")
    (proj / "data.csv").write_text("1,2,3\n")
    before = file_tree(proj)
    _refused(_avss("run", cfg, "--out", str(proj)), "proj: a non-empty folder that avss did not write")
    assert file_tree(proj) == before
    # a marker file whose content avss did not write
    other = tmp_path / "other"
    other.mkdir()
    (other / ".avss").write_text("my own notes\n")
    (other / "data.csv").write_text("4,5,6\n")
    _refused(_avss("run", cfg, "--out", str(other)), "other: a non-empty folder that avss did not write")
    assert file_tree(other) == {".avss": b"my own notes\n", "data.csv": b"4,5,6\n"}


def test_out_named_like_a_temporary_folder_is_refused(tmp_path):
    cfg = _write(tmp_path / "cfg" / "c.toml", TINY)
    _refused(_avss("run", cfg, "--out", str(tmp_path / ".avss-tmp-999999-results")), ".avss-tmp-")
    assert sorted(os.listdir(tmp_path)) == ["cfg"]


def test_stale_cleanup_removes_only_dead_runs_with_the_marker(tmp_path):
    cfg = _write(tmp_path / "cfg" / "c.toml", TINY)
    dead = _dead_pid()
    mine = {
        ".avss-tmp-notes": "no PID in the name",
        f".avss-tmp-{dead}-results": "a dead PID, but no marker",
        f".avss-tmp-{dead}-fake": "a dead PID, a .avss of the user's",
        ".avss-tmp-99999999999999999999999-x": "not a PID",
    }
    for name, text in mine.items():
        _write(tmp_path / name / "notes.txt", text)
    (tmp_path / f".avss-tmp-{dead}-fake" / ".avss").mkdir()
    before = file_tree(tmp_path)
    # what a run killed by SIGKILL leaves: its marker is written first
    stale = tmp_path / f".avss-tmp-{dead}-abcd1234"
    stale.mkdir()
    (stale / ".avss").write_text(f"written by avss 0.1.0, run {'0' * 32}\n")
    (stale / "metrics.json").write_text("{}")
    out = tmp_path / "o"
    r = _avss("run", cfg, "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert not stale.exists()
    after = file_tree(tmp_path)
    assert {k: v for k, v in after.items() if not k.startswith("o")} == before
    # the marker of the run: a regular file holding the tool, its version and a run id
    marker = (out / ".avss").read_text()
    assert marker.startswith("written by avss ") and ", run " in marker and not (out / ".avss").is_symlink()


def test_out_that_cannot_be_replaced_is_refused_before_the_work(tmp_path):
    """An earlier avss output made immutable (`chattr +i`): the run cannot move it aside, so it
    refuses at once (exit 2, one line) instead of failing after the work, and the folder is
    untouched."""
    import shutil

    if shutil.which("chattr") is None:
        pytest.skip("chattr is not installed")
    cfg = _write(tmp_path / "cfg" / "c.toml", TINY)
    out = tmp_path / "out"
    r = _avss("run", cfg, "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    before = file_tree(out)
    if subprocess.run(["chattr", "+i", str(out)], capture_output=True).returncode != 0:
        pytest.skip("this file system does not take the immutable flag")
    try:
        _refused(_avss("run", cfg, "--out", str(out)), "out: cannot be replaced")
        assert file_tree(out) == before
        assert sorted(os.listdir(tmp_path)) == ["cfg", "out"]
    finally:
        subprocess.run(["chattr", "-i", str(out)], capture_output=True)


def test_out_with_a_newline_is_reported_on_one_line(tmp_path):
    """A run into a folder whose name holds a newline works, and its report names the folder on
    one line, escaped (`avss_jax.model.schema.esc`), as every message does."""
    cfg = _write(tmp_path / "cfg" / "c.toml", TINY)
    out = tmp_path / "my\nresults"
    r = _avss("run", cfg, "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert out.is_dir()
    wrote = [line for line in r.stdout.splitlines() if "wrote" in line]
    assert len(wrote) == 1 and "my\\nresults" in wrote[0], r.stdout
