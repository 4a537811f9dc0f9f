"""Compiled programs kept on disk between `avss` commands, so that a warm command answers in
seconds. Edge code: the core stays pure; `avss run` calls its programs through `Programs`.

JAX's persistent compilation cache (`avss_jax._runtime.configure_cache`) saves the XLA compile of
a warm run, but each run still traces its Python and lowers it to find the cache entry, once per
program (the NPC's most of all): a large share of a warm `avss run configs/paper.toml`
(`benchmarks/bench_startup.py`). `Programs.call(fn, *args)` computes what `eqx.filter_jit(fn)(*args)`
computes (same jaxpr, same compiled code: the results are bit-identical, tested), and keeps the
compiled executable (`jax.experimental.serialize_executable`) in `FOLDER/KEY.pkl`, so that the
next process with the same program loads it instead of tracing, lowering and compiling.

The key is a SHA-256 of everything the executable depends on:

- the bytes of every `.py` file of the `avss_jax` package (any edit of the code is a new key);
- the versions of jax, jaxlib and equinox, the backend and its version, the device count, the
  `XLA_FLAGS` (instruction set) and `jax_enable_x64`;
- the function (module, name, bytecode), and the arguments with every array replaced by its shape and
  dtype: the static fields and non-array leaves (the controller's kind, `saturate`, the
  horizon, `n_steps`, ...) are pickled as they are, so a change of any of them is a new key.

Array *values* are not in the key (they are the program's inputs, as under `jit`), so another
`plant.ms` or pole set loads the same program. An entry that cannot be read (truncated, from an
older jaxlib, corrupt, or one that fails when run) is compiled again and overwritten; an entry
is written to a temporary file and renamed, so a concurrent or interrupted run leaves whole
files only; the folder keeps the `MAX_ENTRIES` most recently used. Arguments that cannot be pickled (a
closure) and programs with kernels other than LAPACK's (a host callback) are compiled as under
`filter_jit`, without an entry. An entry is compiled afresh rather than taken from JAX's
compilation cache (an executable loaded from there serializes without its machine code), so the
first run after an edit of the code compiles its programs once more. The folder is
`$XDG_CACHE_HOME/avss_jax/programs` (with the compilation cache; `AVSS_JAX_CACHE=0` switches
both off). Load only entries this user wrote: unpickling an executable runs code.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import re
import sys
import tempfile
import types

import equinox as eqx
import jax
import jaxlib
import numpy as np
from jax.experimental import serialize_executable

from .. import _runtime

MAX_ENTRIES = 128  # ~0.1-2 MB each
_FINGERPRINT: list = []


def _code_fingerprint() -> bytes:
    """SHA-256 over the package's `.py` files (paths and bytes), once per process."""
    if not _FINGERPRINT:
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        h = hashlib.sha256()
        for d, dirs, files in os.walk(root):
            dirs[:] = sorted(x for x in dirs if x != "__pycache__")
            for f in sorted(files):
                if f.endswith(".py"):
                    p = os.path.join(d, f)
                    h.update(os.path.relpath(p, root).encode())
                    with open(p, "rb") as fh:
                        h.update(hashlib.sha256(fh.read()).digest())

        dev = jax.devices()[0]
        env = (
            jax.__version__,
            jaxlib.__version__,
            eqx.__version__,
            dev.platform,
            dev.client.platform_version,
            jax.device_count(),
            os.environ.get("XLA_FLAGS", ""),
            bool(jax.config.jax_enable_x64),
            sys.version_info[:2],
        )
        h.update(repr(env).encode())
        _FINGERPRINT.append(h.digest())
    return _FINGERPRINT[0]


class _KeyPickler(pickle.Pickler):
    """Pickles a key's skeleton, with a function as its module, qualified name, first line and
    bytecode (the activation `jnp.tanh` of an NN model is a jitted function that plain pickle
    refuses, and `eqx.nn.MLP`'s identity final activation is a lambda). A function with a
    closure has state its name does not show: refused (no key, no entry)."""

    def persistent_id(self, obj):
        if type(obj).__name__ == "PjitFunction":
            obj = getattr(obj, "__wrapped__", obj)
        if isinstance(obj, types.BuiltinFunctionType):
            return ("builtin", obj.__module__, obj.__qualname__)
        if isinstance(obj, types.FunctionType):
            if obj.__closure__:
                raise pickle.PicklingError(f"{obj!r} has a closure")
            c = obj.__code__
            return ("function", obj.__module__, obj.__qualname__, c.co_firstlineno, _code_digest(c))
        return None


def _code_digest(c: types.CodeType) -> str:
    """A function's bytecode, constants (nested code objects included) and names, hashed."""
    h = hashlib.sha256(c.co_code + repr(c.co_names).encode())
    for k in c.co_consts:
        if isinstance(k, types.CodeType):
            h.update(_code_digest(k).encode())
        elif isinstance(k, frozenset):  # its repr's order depends on the string hash seed
            h.update(repr(sorted(map(repr, k))).encode())
        else:
            h.update(repr(k).encode())
    return h.hexdigest()


def _key_bytes(obj) -> bytes:
    with io.BytesIO() as f:
        _KeyPickler(f, protocol=4).dump(obj)
        return f.getvalue()


class _Aval:
    """An array's place in a key: its shape and dtype (its values are the program's inputs)."""

    def __init__(self, x):
        self.shape = tuple(np.shape(x))
        self.dtype = str(x.dtype)
        self.weak = bool(getattr(x, "weak_type", False))


def for_this_process() -> Programs | None:
    """The `Programs` of an `avss` command whose compilation cache is on (`programs/` beside
    JAX's entries), else None (`cli.main([...])` called from Python, `AVSS_JAX_CACHE=0`)."""

    cache = _runtime.STATE.get("cache")
    return Programs(os.path.join(cache, "programs")) if cache and _runtime.is_cli() else None


class Programs:
    """`call(fn, *args, **kwargs)`: `eqx.filter_jit(fn)(*args, **kwargs)`, with the compiled
    program loaded from `folder` when a process with the same key wrote it (module docstring).
    `folder=None`: no disk entries (programs are still compiled once per key in this process).
    Counts what it did in `loaded`, `compiled` and `reused`."""

    def __init__(self, folder: str | None):
        self.folder = folder
        self._mem: dict = {}
        self._pending: dict = {}
        self._jitted: dict = {}
        self._pool = None
        self.loaded = self.compiled = self.reused = 0

    def prefetch(self, fn, *args, **kwargs) -> None:
        """Start reading the entry of `call(fn, *args, **kwargs)` in a background thread
        (loading an executable links its machine code, mostly outside the GIL, so the loads
        overlap the main thread's work)."""
        key = self._key(fn, (args, kwargs))
        path = self._path(key)
        if path is None or key in self._mem or key in self._pending or not os.path.exists(path):
            return
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(min(_runtime.cores(), 4))
        self._pending[key] = self._pool.submit(self._read, key)

    def close(self) -> None:
        """Stop the prefetch threads (the entries not yet used stay on disk)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._pending.clear()

    def call(self, fn, *args, **kwargs):
        tree = (args, kwargs)
        dyn, static = eqx.partition(tree, eqx.is_array)
        leaves, in_def = jax.tree_util.tree_flatten(dyn)
        key = self._key(fn, tree)
        if key is None:  # no stable key: as `filter_jit` (traced once per structure, no entry)
            if fn not in self._jitted:
                self._jitted[fn] = eqx.filter_jit(fn)
                self.compiled += 1
            return self._jitted[fn](*args, **kwargs)
        if key in self._mem:
            self.reused += 1
            compiled, out_def = self._mem[key]
            return jax.tree_util.tree_unflatten(out_def, compiled(*leaves))
        pending = self._pending.pop(key, None)
        entry = pending.result() if pending is not None else self._read(key)
        out = None
        if entry is not None:
            compiled, out_def = entry
            try:
                out = jax.block_until_ready(compiled(*leaves))  # a failure surfaces here
                self.loaded += 1
            except Exception:  # an entry that loads but does not run: compiled and replaced
                out = None
        if out is None:
            compiled, out_def = self._compile(fn, in_def, static, leaves, key)
            out = compiled(*leaves)
            self.compiled += 1
        self._mem[key] = (compiled, out_def)
        return jax.tree_util.tree_unflatten(out_def, out)

    def describe(self) -> str:
        where = self.folder if self.folder else "this process only"
        return f"programs: {self.loaded} loaded, {self.compiled} compiled, {self.reused} reused ({where})"

    def _key(self, fn, tree) -> str | None:
        skeleton = jax.tree_util.tree_map(lambda x: _Aval(x) if eqx.is_array(x) else x, tree)
        try:
            blob = _key_bytes((fn, skeleton))
        except Exception:  # a closure, a lambda, an object pickle refuses: compiled, not kept
            return None
        return hashlib.sha256(_code_fingerprint() + blob).hexdigest()

    def _path(self, key):
        return None if self.folder is None or key is None else os.path.join(self.folder, key + ".pkl")

    def _read(self, key):
        path = self._path(key)
        if path is None or not os.path.exists(path):
            return None

        try:
            with open(path, "rb") as f:
                payload, in_tree, out_tree, skeleton, targets = pickle.load(f)
            if targets:  # the LAPACK kernels are bound on first use by JAX's lowering, which a
                # loaded program skips: bind them now (a call to an unbound one crashes)
                from jax._src.lax import linalg

                linalg.initialize_lapack()
            compiled = serialize_executable.deserialize_and_load(
                payload, in_tree, out_tree, execution_devices=jax.devices()[:1]
            )
            out_def = jax.tree_util.tree_structure(pickle.loads(skeleton))
        except Exception:  # unreadable: compile again, and overwrite it
            return None
        try:
            os.utime(path)  # used now: `_prune` keeps the most recently used entries
        except OSError:
            pass
        return compiled, out_def

    def _compile(self, fn, in_def, static, leaves, key):
        out_defs = []

        def flat(*lv):
            args, kwargs = eqx.combine(jax.tree_util.tree_unflatten(in_def, lv), static)
            out_leaves, out_def = jax.tree_util.tree_flatten(fn(*args, **kwargs))
            out_defs.append(out_def)
            return out_leaves

        lowered = jax.jit(flat).lower(*leaves)
        path = self._path(key)
        if path is None:
            return lowered.compile(), out_defs[0]
        # An executable that JAX's compilation cache loaded serializes without its machine code
        # (running it in the next process fails: "Function ... not found"), so an entry is
        # compiled afresh: the cache is switched off for this compile (JAX decides once per
        # process whether it is used; `reset_cache` makes it decide again).
        from jax.experimental.compilation_cache import compilation_cache

        was = jax.config.jax_enable_compilation_cache
        jax.config.update("jax_enable_compilation_cache", False)
        compilation_cache.reset_cache()
        try:
            compiled = lowered.compile()
        finally:
            jax.config.update("jax_enable_compilation_cache", was)
            compilation_cache.reset_cache()
        self._write(path, compiled, out_defs[0])
        return compiled, out_defs[0]

    def _write(self, path, compiled, out_def):
        try:
            targets = sorted(set(re.findall(r'custom_call_target="([^"]+)"', compiled.as_text())))
            if any(not t.startswith("lapack_") for t in targets):
                return  # a kernel this module does not know how to bind on load: not kept
            payload, in_tree, out_tree = serialize_executable.serialize(compiled)
            # The output's structure as a pickled skeleton (its leaves int8 zeros): equinox
            # modules' tree definitions do not survive pickling, their instances do.
            skeleton = pickle.dumps(
                jax.tree_util.tree_unflatten(out_def, [np.int8(0)] * out_def.num_leaves), protocol=4
            )
            blob = pickle.dumps((payload, in_tree, out_tree, skeleton, targets), protocol=4)
            os.makedirs(self.folder, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.folder, suffix=".tmp")
        except Exception:  # a read-only folder, an executable that cannot be serialized: this
            return  # run is unaffected, the next one compiles again
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(blob)
            os.replace(tmp, path)
        except OSError:  # e.g. a full disk: no entry, and no partial file
            try:
                os.remove(tmp)
            except OSError:
                pass
        self._prune()

    def _prune(self) -> None:
        """Keep the `MAX_ENTRIES` most recently written or loaded entries (each edit of the code
        makes new keys; the old entries would otherwise pile up)."""
        try:
            entries = [e for e in os.scandir(self.folder) if e.name.endswith(".pkl")]
            entries.sort(key=lambda e: e.stat().st_mtime, reverse=True)
            for e in entries[MAX_ENTRIES:]:
                os.remove(e.path)
        except OSError:  # another process pruned first
            pass
