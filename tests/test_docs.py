"""The README and the documentation site (`mkdocs.yml`, `docs/`): the generated reference pages
equal a fresh generation from the code, every config key the schema accepts is documented, the
site builds with `mkdocs build --strict`, every anchor and test that the text or the code cites
exists, every Python example runs, and the README stays short and links to every page."""

from __future__ import annotations

import glob
import importlib.util
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = os.path.join(ROOT, "docs")
README = os.path.join(ROOT, "README.md")
PAGES = sorted(glob.glob(os.path.join(DOCS, "**", "*.md"), recursive=True))
TEXTS = [README, *PAGES]


def _read(path: str) -> str:
    with open(path, encoding="utf-8") as f:
        return f.read()


def _rel(path: str) -> str:
    return os.path.relpath(path, ROOT)


def _gen():
    spec = importlib.util.spec_from_file_location("gen_reference", os.path.join(DOCS, "gen_reference.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# -- (a), (b): the generated reference pages ----------------------------------------------------


def test_generated_reference_pages_equal_a_fresh_generation():
    stale = [_rel(p) for p, text in _gen().generate().items() if not os.path.exists(p) or _read(p) != text]
    assert not stale, f"stale: {', '.join(stale)}; run python docs/gen_reference.py and commit the pages"


def _config_classes():
    """`{class: heading prefix}` for every table that a config's schema reads."""
    from avss_jax.config import CONTROLLERS, REFERENCES, ROADS, SECTIONS
    from avss_jax.nn.nn_lie import LieIdentifySettings
    from avss_jax.studies.identification import IdentifySettings
    from avss_jax.studies.tune_settings import ScenarioGrid, TuneConfig, TuneSettings

    classes = [*SECTIONS.values(), *REFERENCES.values(), *ROADS.values(), *CONTROLLERS.values()]
    return [
        *dict.fromkeys(
            [*classes, TuneConfig, TuneSettings, ScenarioGrid, IdentifySettings, LieIdentifySettings]
        )
    ]


def _tables_by_class(text: str) -> dict[str, str]:
    """`{"module.Class": the table after its "Read by" line}` of the config reference."""
    out = {}
    for m in re.finditer(r"Read by `([\w.]+)`\.\n\n((?:\|.*\n)+)", text):
        out[m.group(1)] = m.group(2)
    return out


def test_every_key_the_schema_accepts_is_in_the_config_reference():
    from avss_jax.model.schema import keys_of
    from avss_jax.studies.sweep.spec import _SPEC_KEYS

    text = _read(os.path.join(DOCS, "reference", "config.md"))
    tables = _tables_by_class(text)
    missing = []
    for cls in _config_classes():
        keys = keys_of(cls)
        if not keys:
            continue
        table = tables.get(f"{cls.__module__}.{cls.__qualname__}", "")
        missing += [f"{cls.__name__}.{k}" for k in keys if f"| `{k}` |" not in table]
    sweep = text[text.index("## `[sweep]`") :]
    missing += [f"sweep.{k}" for k in _SPEC_KEYS if f"| `{k}` |" not in sweep]
    assert not missing, f"config keys missing from docs/reference/config.md: {missing}"
    assert "`name`" in text and "`kind`" in text


# -- (c): the site builds strictly, and what the text cites exists ------------------------------


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    if importlib.util.find_spec("mkdocs") is None:
        pytest.fail("mkdocs is a test dependency: pip install -e '.[test]'")
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out


def test_mkdocs_build_strict_passes(site):
    for page in PAGES:
        rel = os.path.relpath(page, DOCS)[: -len(".md")]
        html = "index.html" if rel == "index" else os.path.join(rel, "index.html")
        assert os.path.isfile(os.path.join(site, html)), html


def _code_files():
    for pattern in (
        "avss_jax/**/*.py",
        "experiments/**/*.py",
        "benchmarks/**/*.py",
        "tests/**/*.py",
        "configs/*.toml",
    ):
        yield from glob.glob(os.path.join(ROOT, pattern), recursive=True)


def test_every_docs_anchor_the_code_cites_exists(site):
    """Each `docs/<page>.md#<anchor>` in a docstring, comment or config resolves on the built site."""
    bad = []
    for path in _code_files():
        for page, anchor in set(re.findall(r"docs/([\w/-]+)\.md(?:#([\w-]+))?", _read(path))):
            html = os.path.join(site, "index.html" if page == "index" else os.path.join(page, "index.html"))
            if not os.path.isfile(html):
                bad.append(f"{_rel(path)}: docs/{page}.md")
            elif anchor and f'id="{anchor}"' not in _read(html):
                bad.append(f"{_rel(path)}: docs/{page}.md#{anchor}")
    assert not bad, bad


def test_every_test_the_text_cites_exists():
    """`tests/FILE.py::NAME` in the README or a page names a test that is there."""
    bad = []
    for path in TEXTS:
        for file, name in re.findall(r"(tests/[\w/]+\.py)::(\w+)", _read(path)):
            target = os.path.join(ROOT, file)
            if not os.path.isfile(target) or not re.search(rf"^def {name}\(", _read(target), re.M):
                bad.append(f"{_rel(path)}: {file}::{name}")
    assert not bad, bad


# -- (d): every Python example runs ---------------------------------------------------------------


def _examples():
    """Each distinct ```python block of the README and the pages, once, with where it first is."""
    seen = {}
    for path in TEXTS:
        text = _read(path)
        for m in re.finditer(r"^```python\n(.*?)^```", text, re.S | re.M):
            line = text[: m.start()].count("\n") + 1
            seen.setdefault(m.group(1), f"{_rel(path)}:{line}")
    return [pytest.param(code, id=where) for code, where in seen.items()]


@pytest.mark.parametrize("code", _examples())
def test_python_example_runs(code):
    """As a reader runs it: a fresh interpreter in the repository root (examples switch float64 on
    themselves, as the package docstring asks)."""
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]


# -- (e): the README, and what no page may hold ---------------------------------------------------


def test_readme_is_short_and_links_every_page():
    text = _read(README)
    assert len(text.splitlines()) <= 200
    unlinked = [_rel(p) for p in PAGES if not re.search(rf"\]\({re.escape(_rel(p))}(#[\w-]+)?\)", text)]
    assert not unlinked, f"README.md links to no {unlinked}"


def test_readme_keeps_the_commands_ci_runs():
    text = _read(README)
    assert "pip install -e . && avss run configs/paper.toml --out results/paper" in text
    ci = _read(os.path.join(ROOT, ".ci", "run"))
    assert (
        'python -m pip install -e ".[test]"' in ci
        and "ulimit -s 1048576" in ci
        and "python -m pytest -q" in ci
    )
    assert 'pip install -e ".[test]" && (ulimit -s 1048576 2>/dev/null; python -m pytest -q)' in text


def test_no_history_or_unreachable_references():
    pattern = re.compile(r"(issue|session) [0-9]|MODEL[-]NOTES|measured once|not regenerated", re.I)
    bad = [f"{_rel(p)}: {m.group(0)}" for p in TEXTS for m in pattern.finditer(_read(p))]
    assert not bad, bad
