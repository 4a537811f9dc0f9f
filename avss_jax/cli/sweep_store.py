"""The sweep's on-disk state: the output folder's lock (`SweepLock`) and the store of finished
chunks (`ChunkStore`, checksummed `.npz` files written atomically), which lets an interrupted
sweep resume.
"""

from __future__ import annotations

import fcntl
import glob
import hashlib
import json
import os
import shutil
import socket
import sys
import time

import numpy as np

from .common import UserError

LOCK_NAME = ".avss-sweep.lock"
TMP_NAME = ".avss-sweep-tmp"  # the final outputs are written here, then moved in
OUTPUTS = ("config.toml", "sweep.csv", "sweep.parquet", "summary.json", "sweep_info.json")


def _log(msg):
    print(f"[avss sweep] {msg}", file=sys.stderr, flush=True)


class SweepLock:
    """One sweep per folder: an exclusive `fcntl.flock` on `DIR/.avss-sweep.lock`, held until
    `release` (or the process's exit: the kernel drops it, so a killed sweep leaves no stale
    lock). The file names the holder (`pid PID on HOST since TIME`)."""

    def __init__(self, folder: str, shown: str | None = None):
        self.folder = folder
        self.shown = shown or folder
        self.path = os.path.join(folder, LOCK_NAME)
        self.fd = None

    def acquire(self) -> SweepLock:
        try:  # the write probe: root passes os.access, not a read-only mount or /sys
            os.makedirs(self.folder, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise UserError(f"{self.shown}: cannot write there ({e.strerror or e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 4096).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise UserError(
                f"{self.shown}: another sweep is writing into this folder ({holder}); "
                "wait for it or choose another --out"
            ) from None
        os.ftruncate(fd, 0)
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()} since {stamp}\n".encode())
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing drops the flock; the file stays as the folder's mark
            self.fd = None


class ChunkStore:
    """The completed chunks of one sweep in `DIR/chunks`. File I/O only; the numbers come from
    `avss_jax.studies.sweep.ChunkRunner`. Used by process 0 alone, under the `SweepLock`."""

    def __init__(self, folder: str, plan):
        self.folder = folder
        self.plan = plan

    def path(self, i: int) -> str:
        return os.path.join(self.folder, f"chunk_{i:05d}.npz")

    def stored_hash(self) -> str | None:
        """The spec hash in `spec.json`: None if there is none, "" if it is unreadable."""
        spec = os.path.join(self.folder, "spec.json")
        if not os.path.exists(spec):
            return None
        try:
            with open(spec) as f:
                return str(json.load(f)["spec_hash"])
        except (OSError, ValueError, KeyError, TypeError):
            return ""

    def prepare(self, fresh: bool, shown: str) -> None:
        """Refuse a folder of another sweep (unless `fresh`), remove what `fresh` discards and
        what a killed run left (temporary files), and record this sweep in `spec.json`."""
        old = self.stored_hash()
        stale = sorted(glob.glob(os.path.join(self.folder, "chunk_*.npz")))
        if old is not None and old != self.plan.spec_hash and not fresh:
            what = "an unreadable chunks/spec.json" if old == "" else f"another sweep ({old[:12]})"
            raise UserError(
                f"{shown}: holds {what}, not this one ({self.plan.spec_hash[:12]}: config, "
                "scenarios, chunk size or JAX version differ); use --fresh to discard it, or "
                "another --out"
            )
        out = os.path.dirname(self.folder)
        if fresh:
            if stale:
                _log(f"discarding {len(stale)} stored chunks (--fresh)")
            for p in stale:
                os.remove(p)
            for name in OUTPUTS:
                if os.path.exists(os.path.join(out, name)):
                    os.remove(os.path.join(out, name))
            shutil.rmtree(os.path.join(out, "figures"), ignore_errors=True)
        for p in glob.glob(os.path.join(self.folder, "*.tmp")):  # a killed `save`
            os.remove(p)
        shutil.rmtree(os.path.join(out, TMP_NAME), ignore_errors=True)  # a killed final write
        os.makedirs(self.folder, exist_ok=True)
        meta = {
            "spec_hash": self.plan.spec_hash,
            "n_scenarios": self.plan.n_scenarios,
            "n_chunks": self.plan.n_chunks,
            "chunk_size": self.plan.chunk_size,
            "keys": list(self.plan.keys),
            "controllers": list(self.plan.controllers),
        }
        _atomic_write(os.path.join(self.folder, "spec.json"), json.dumps(meta, indent=2).encode())

    def load(self, i: int):
        """Chunk `i`'s host results if stored and trustworthy, else None (with the reason)."""
        path = self.path(i)
        if not os.path.exists(path):
            return None, None
        values = self.plan.chunk(i)
        m = values.shape[0]
        try:
            with open(path, "rb") as f, np.load(f, allow_pickle=False) as npz:
                z = {k: npz[k] for k in npz.files}
                if CHECKSUM not in z:
                    return None, "no checksum"
                if str(z[CHECKSUM]) != checksum(z):
                    return None, "checksum mismatch: its contents changed after it was written"
                if str(z["spec_hash"]) != self.plan.spec_hash or int(z["index"]) != i:
                    return None, "another sweep"
                if not np.array_equal(z["values"], values):
                    return None, "different scenarios"
                names = [str(n) for n in z["metric_names"]]
                out = {}
                for c in self.plan.controllers:
                    out[c] = {}
                    for k in names:
                        a = z[f"{c}.{k}"]
                        if a.shape != (m,):
                            return None, f"{c}.{k} has shape {a.shape}, expected ({m},)"
                        out[c][k] = a
                return out, None
        except Exception as e:  # a truncated or corrupt file is recomputed, never trusted
            return None, f"unreadable ({type(e).__name__})"

    def save(self, i: int, values: np.ndarray, host: dict) -> None:
        names = list(next(iter(host.values())))
        arrays = {
            "spec_hash": np.array(self.plan.spec_hash),
            "index": np.array(i),
            "values": np.asarray(values),
            "metric_names": np.array(names),
        }
        for c, ms in host.items():
            for k, a in ms.items():
                arrays[f"{c}.{k}"] = np.asarray(a)
        arrays[CHECKSUM] = np.array(checksum(arrays))
        path = self.path(i)
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)


CHECKSUM = "checksum"  # the array of a chunk file that holds `checksum` of the others


def checksum(arrays: dict) -> str:
    """SHA-256 (hex) of a chunk's arrays but `CHECKSUM`: each name, dtype, shape and bytes, in
    name order (the order in which `np.savez` stores them does not matter)."""
    h = hashlib.sha256()
    for name in sorted(k for k in arrays if k != CHECKSUM):
        a = np.ascontiguousarray(arrays[name])
        h.update(json.dumps([name, a.dtype.str, list(a.shape)]).encode() + b"\0")
        h.update(a.tobytes())
    return h.hexdigest()


def _atomic_write(path: str, data: bytes) -> None:
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)
