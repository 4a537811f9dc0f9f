"""The generated blocks of the README and the docs, and how a fresh run is compared with them.

Each section of `python -m experiments.reproduce` renders one Markdown block, published between
`<!-- reproduce:NAME -->` and `<!-- /reproduce:NAME -->` in exactly one of `README.md` and
`docs/**/*.md`. `find_blocks` reads them, `write_blocks` replaces them, and `disagreements`
compares a published block with a fresh rendering under the section's `Policy`:

- **exact** (the default, for contracting loops): the words are equal and each number equals
  its published value to the precision shown (one unit of its last printed digit), so that a
  change in the last bit of the arithmetic, which moves a contracting loop by ~1e-15 relative,
  passes, and a changed digit fails.
- **chaotic** (the closed loops through the eq (5) bump that amplify a 1e-14 change to
  millimetres, so that another instruction set is another draw): the words are equal
  (`yes`/`no`, the statuses, the claims in prose); a count of members or scenarios meeting the
  requirements (`k/n`, `k of n`) lies within three binomial standard deviations (plus one) of
  the published count, and the verdict after it (`met`/`fragile`/`not met`) is the count's; a
  cell `x [min, max]` (a nominal run and its ensemble) overlaps the published one when both are
  widened by their own width. Other numbers there are one draw of the chaos and are not
  compared.
- **free** (where a tuner stops on a chaotic loop, its poles and iteration; which random-search
  seeds find a feasible point): nothing is compared; the claims about them (meets the
  requirements, descends) are asserted on the run's `results.json` by `tests/test_reproduce.py`.

A policy names its chaotic and free parts by table column header, by a table row's first cell,
or by a regular expression matched against a whole line.
"""

from __future__ import annotations

import dataclasses
import glob
import math
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_BLOCK = re.compile(r"<!-- reproduce:(\w+) -->\n(?:(.*?)\n)?<!-- /reproduce:\1 -->", re.S)
# a number that is not part of a name (`n_sub1`, `x2`, `Lf^4` stay words; `1.6x` is a number)
_NUM = re.compile(r"(?<![\w^])(?<!\d\.)[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?(?!\d)")


def block_files(root: str = ROOT) -> list[str]:
    """README.md and every Markdown page under docs/, in a fixed order."""
    pages = sorted(glob.glob(os.path.join(root, "docs", "**", "*.md"), recursive=True))
    return [os.path.join(root, "README.md"), *pages]


def find_blocks(root: str = ROOT) -> dict[str, tuple[str, str]]:
    """`{name: (file, markdown)}` for every published block. A block published twice is an
    error (`ValueError` naming both files), so each number has one home."""
    out: dict[str, tuple[str, str]] = {}
    for path in block_files(root):
        if not os.path.exists(path):
            continue
        with open(path) as f:
            text = f.read()
        for m in _BLOCK.finditer(text):
            name = m.group(1)
            if name in out:
                raise ValueError(f"block {name!r} is published twice: {out[name][0]} and {path}")
            out[name] = (path, m.group(2) or "")
    return out


def write_blocks(blocks: dict[str, str], root: str = ROOT) -> list[str]:
    """Replace each published block by its new body, in the file that holds it; returns the
    files written. A block with no home is an error naming it."""
    homes = find_blocks(root)
    missing = [n for n in blocks if n not in homes]
    if missing:
        name = missing[0]
        raise SystemExit(f"reproduce: no README.md or docs/ page has the block <!-- reproduce:{name} -->")
    written = []
    for path in sorted({homes[n][0] for n in blocks}):
        with open(path) as f:
            text = f.read()
        for name, body in blocks.items():
            if homes[name][0] != path:
                continue
            start, end = f"<!-- reproduce:{name} -->", f"<!-- /reproduce:{name} -->"
            pat = re.compile(rf"{re.escape(start)}\n(?:.*?\n)?{re.escape(end)}", re.S)
            text = pat.sub(lambda m, body=body, start=start, end=end: f"{start}\n{body}\n{end}", text)
        with open(path, "w") as f:
            f.write(text)
        written.append(path)
    return written


@dataclasses.dataclass(frozen=True)
class Policy:
    """Which parts of a block are chaotic or free (module docstring); the rest is exact.

    **Arguments:**

    - `chaotic`: table column headers or row labels (a row's first cell, stripped of backticks)
      whose cells are chaotic, or `re:PATTERN` for whole lines.
    - `free`: the same, for parts compared not at all.
    """

    chaotic: tuple[str, ...] = ()
    free: tuple[str, ...] = ()

    def mode(self, line: str, row: str | None, column: str | None) -> str:
        for kind, sel in (("free", self.free), ("chaotic", self.chaotic)):
            for s in sel:
                if s.startswith("re:") and re.search(s[3:], line):
                    return kind
                if not s.startswith("re:") and s in (row, column):
                    return kind
        return "exact"


def _unit(tok: str) -> float:
    """One unit of the last printed digit of a number token."""
    mant, _, exp = tok.lower().partition("e")
    frac = mant.split(".", 1)[1] if "." in mant else ""
    return 10.0 ** (-len(frac) + (int(exp) if exp else 0))


def _words(s: str) -> str:
    return " ".join(_NUM.sub("#", s).split())


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _exact(old: str, new: str) -> str | None:
    if _words(old) != _words(new):
        return f"words differ: {old!r} -> {new!r}"
    for a, b in zip(_NUM.findall(old), _NUM.findall(new)):
        if abs(float(a) - float(b)) > 1.01 * max(_unit(a), _unit(b)):
            return f"{a} -> {b} in {old!r}"
    return None


_COUNT = re.compile(r"(?<![\w.])(\d+)\s*(?:/|of)\s*(\d+)(?![\w.])")
# a cell "k1 / k2 of n" (two counts of the same n: the sweep's by-speed table) reads as both
_PAIR = re.compile(r"(?<![\w.])(\d+)\s*/\s*(\d+)\s+of\s+(\d+)(?![\w.])")
_VERDICT = re.compile(r"(\d+/\d+): (?:not met|fragile|met)")


def _range(nums: list[str]) -> tuple[float, float] | None:
    """The hull of a cell `x [min, max]` (a nominal run and its ensemble), widened by its own
    width and one printed digit."""
    if len(nums) != 3:
        return None
    v = [float(t) for t in nums]
    w = max(v) - min(v) + max(_unit(t) for t in nums)
    return min(v) - w, max(v) + w


def _count_tol(k: int, n: int) -> float:
    """How far another draw of a count `k` of `n` may land: three binomial standard deviations
    at the published rate (by Laplace's rule of succession), plus one."""
    p = (k + 1) / (n + 2)  # Laplace's rule: a published 0 or n is not a certainty
    return 3.0 * math.sqrt(n * p * (1.0 - p)) + 1.0


def _chaotic(old: str, new: str) -> str | None:
    """Words equal (a verdict after `k/n:` is the count's, compared with it); counts `k/n` or
    `k of n` within `_count_tol`; the widened ranges of `x [min, max]` cells overlap; other
    numbers are one draw of the chaos and free."""
    wo, wn = (_words(_VERDICT.sub(r"\1: verdict", s)) for s in (old, new))
    if wo != wn:
        return f"words differ: {old!r} -> {new!r}"
    co, cn = (_COUNT.findall(_PAIR.sub(r"\1 of \3, \2 of \3", t)) for t in (old, new))
    for (ko, no), (kn, nn) in zip(co, cn):
        if no != nn or abs(int(kn) - int(ko)) > _count_tol(int(ko), int(no)):
            return f"{ko} of {no} -> {kn} of {nn} in {old!r}, outside the binomial spread"
    if "[" in old:
        ro, rn = _range(_NUM.findall(old)), _range(_NUM.findall(new))
        if ro is not None and rn is not None and (rn[0] > ro[1] or ro[0] > rn[1]):
            return f"{new!r} does not overlap {old!r} (each widened by its width)"
    return None


def disagreements(old: str, new: str, policy: Policy = Policy()) -> list[str]:
    """Where a fresh block `new` disagrees with the published `old` under `policy` (module
    docstring); empty when they agree.

    **Arguments:**

    - `old`, `new`: the two Markdown blocks.
    - `policy`: which parts are chaotic or free.

    **Returns:** one line per disagreement, naming the line and the values.
    """
    lo, ln = old.split("\n"), new.split("\n")
    if len(lo) != len(ln):
        return [f"{len(lo)} lines published, {len(ln)} rendered"]
    out: list[str] = []
    header: list[str] | None = None
    for i, (a, b) in enumerate(zip(lo, ln), 1):
        if not a.lstrip().startswith("|"):
            header = None
            mode = policy.mode(a, None, None)
            bad = None if mode == "free" else (_chaotic if mode == "chaotic" else _exact)(a, b)
            if bad:
                out.append(f"line {i}: {bad}")
            continue
        ca, cb = _cells(a), _cells(b)
        if header is None:
            header = ca
        if len(ca) != len(cb):
            out.append(f"line {i}: {len(ca)} cells published, {len(cb)} rendered")
            continue
        row = ca[0].strip("`")
        for j, (x, y) in enumerate(zip(ca, cb)):
            col = header[j].strip("`") if j < len(header) else None
            mode = policy.mode(a, row, col)
            bad = None if mode == "free" else (_chaotic if mode == "chaotic" else _exact)(x, y)
            if bad:
                out.append(f"line {i}, column {col!r}: {bad}")
    return out
