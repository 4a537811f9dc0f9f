"""Property-based: every key of every config section and kind (the schema the Modules define,
`avss_jax.model.schema`), given a value of any TOML type (integers huge and small, floats with inf and
nan, strings with control characters, booleans, dates and times, lists, nested lists, inline
tables, deep nesting), either builds or raises a `ConfigError` whose message is one line and
names the key. Never another exception. In-process `resolve_build`, bounded and derandomised."""

import datetime as dt
import math
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from avss_jax.config import CONTROLLERS, REFERENCES, ROADS, SECTIONS, resolve_build
from avss_jax.model.schema import ConfigError, keys_of

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# the NN controllers need a model file to build at all; the key under test replaces it
MODEL_FILES = {"nnfbl": "table3", "npc": "rich", "nnfbl_continuous": "lie", "nnfbl_2dof": "lie"}

# -- values of every TOML type ------------------------------------------------------------------

_INTS = st.one_of(
    st.integers(),
    st.integers(min_value=-(10**400), max_value=10**400),
    st.sampled_from([0, 1, -1, 2, 8, 1000, 2**31, 2**53 + 1, 2**63 - 1, 2**63, -(2**63), 10**308, 10**309]),
)
_FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=1e-4, max_value=1e3),  # the plausible range: reaches the build
    st.sampled_from(
        [0.0, -0.0, 5e-324, 1e-300, 1e-3, 0.5, 1.0, 1e308, -1e308, math.inf, -math.inf, math.nan]
    ),
)
_CHARS = st.characters(blacklist_categories=("Cs",))  # TOML strings are UTF-8: no surrogates
_STRS = st.one_of(
    st.text(_CHARS, max_size=12),
    st.text(st.characters(max_codepoint=0x9F), max_size=6),  # C0 and C1 control characters
    st.sampled_from(
        [
            "",
            " ",
            "\n",
            "a\x00b",
            "\x1b[31m",
            "\u2028",
            "x" * 300,
            "rk4",
            "bump",
            "pid",
            "steps",
            "continuous",
            "discrete",
            "A",
            "models/table3",
            "~",
            "..",
            "/",
        ]
    ),
)
_DATES = st.one_of(
    st.datetimes(),
    st.datetimes(timezones=st.just(dt.UTC)),
    st.dates(),
    st.times(),
)
_SCALARS = st.one_of(_INTS, _FLOATS, _STRS, st.booleans(), _DATES)
_VALUES = st.recursive(
    _SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.text(_CHARS, max_size=6), inner, max_size=3),
    ),
    max_leaves=8,
)
# lists that pass the type checks, so the classes' own checks (and the build) see them
_NUMBER_LISTS = st.one_of(
    st.lists(_FLOATS, max_size=5),
    st.lists(st.lists(_FLOATS, min_size=1, max_size=3), max_size=3),  # pole pairs, and bad ones
    st.lists(st.floats(min_value=-200.0, max_value=-0.1), min_size=1, max_size=6),
)


def _nest(value, depth, table):
    for _ in range(depth):
        value = {"k": value} if table else [value]
    return value


# nesting as deep as a config may hold (`cli.common.MAX_DEPTH`, 32, counting its own tables)
_DEEP = st.builds(_nest, _SCALARS, st.integers(1, 28), st.booleans())
VALUES = st.one_of(_VALUES, _NUMBER_LISTS, _DEEP)

# the edge values, each tried on every key (`test_edge_values`); hypothesis draws them too
EDGES = [
    0, 1, -1, 2**63 - 1, 2**63, -(2**63) - 1, 10**400, -(10**400),
    0.0, -0.0, 5e-324, 1e-300, 0.5, 1.0, 1e3, 1e308, -1e308, math.inf, -math.inf, math.nan,
    "", " ", "\n", "a\x00b", "\x1b[31m", "\u2028", "\x85", "x" * 300, "rk4", "bump",
    True, False,
    dt.datetime(2020, 1, 1), dt.datetime(2020, 1, 1, tzinfo=dt.UTC), dt.date(2020, 1, 1), dt.time(12),
    [], [1.0], [1, "a"], [[]], [[1.0]], [[1.0, 2.0]], [[1.0, 2.0, 3.0]],
    [-60.0, -60.0, -69.0, -69.0], [[-66.0, 4.9], [-66.0, -4.9]], [0.5, 0.25],
    {}, {"a": 1}, {"kind": "bump"},
    _nest(1.0, 28, False), _nest(1.0, 28, True),
]  # fmt: skip
VALUES = st.one_of(st.sampled_from(EDGES), VALUES)

# -- the keys -----------------------------------------------------------------------------------


def _targets():
    """`(group, [(config builder, the key's name in messages)])`: every key of every section and
    kind, the `kind` and `name` keys too."""
    groups = {}
    for sec, cls in SECTIONS.items():
        groups[sec] = [(_section(sec, k), f"{sec}.{k}") for k in keys_of(cls)]
    for kind, cls in REFERENCES.items():
        groups[f"reference.{kind}"] = [
            (_kinded("reference", kind, k), f"reference.{k}") for k in keys_of(cls)
        ]
    groups["reference.kind"] = [(_section("reference", "kind"), "reference.kind")]
    for kind, cls in ROADS.items():
        keys = [(_kinded("road", kind, k), f"road.{k}") for k in keys_of(cls)]
        groups[f"road.{kind}"] = keys + [(_section("road", "kind"), "road.kind")]
    for kind, cls in CONTROLLERS.items():
        keys = [(_controller(kind, k), f"controllers.c.{k}") for k in keys_of(cls)]
        keys += [
            (_controller(kind, "kind"), "controllers.c.kind"),
            (_controller(kind, "name"), "controllers[0].name"),
        ]
        groups[f"controllers.{kind}"] = keys
    return groups


def _section(sec, key):
    return lambda v: {sec: {key: v}}


def _kinded(sec, kind, key):
    return lambda v: {sec: {"kind": kind, key: v}}


def _controller(kind, key):
    def make(v):
        c = {"name": "c", "kind": kind}
        if kind in MODEL_FILES:
            c["model_file"] = os.path.join(REPO, "models", MODEL_FILES[kind])
        c[key] = v
        return {"controllers": [c]}

    return make


TARGETS = _targets()


def test_every_key_is_covered():
    n = sum(len(keys_of(c)) for c in (*SECTIONS.values(), *REFERENCES.values(), *ROADS.values()))
    n += sum(len(keys_of(c)) + 2 for c in CONTROLLERS.values())
    assert sum(len(v) for v in TARGETS.values()) == n + 1 + len(ROADS)  # + reference.kind, road.kind


@pytest.mark.parametrize("group", sorted(TARGETS))
def test_any_value_builds_or_is_one_line_naming_the_key(group):
    targets = TARGETS[group]

    @settings(
        max_examples=120,
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
    )
    @given(st.sampled_from(targets), VALUES)
    def check(target, value):
        _check(*target, value)

    check()


def _check(make, key, value):
    try:
        resolve_build(make(value))
    except ConfigError as e:
        msg = str(e)
        assert msg and len(msg.splitlines()) == 1 and "\n" not in msg, msg
        assert key in msg, (key, msg)


@pytest.mark.parametrize("group", sorted(TARGETS))
def test_edge_values(group):
    """Every edge value on every key of the group, exhaustively."""
    for make, key in TARGETS[group]:
        for value in EDGES:
            _check(make, key, value)
