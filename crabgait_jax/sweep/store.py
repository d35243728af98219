"""The sweep's results store: ``DIR/results.zarr``, a labelled xarray/zarr Dataset that is both
the checkpoint and the result.

``xr.open_zarr(DIR + "/results.zarr")`` gives dimension ``gait`` and one dimension per grid axis
(coordinates = the axis values in the config's units), or ``gait`` × ``sample`` for random
sampling (the sampled values as coordinates along ``sample``); one data variable per metric;
attrs with the config, its hash, package versions and the git revision.

Work is split into *chunks*: contiguous ranges of a gait's flat (C-order) set index that are
rectangular blocks of the grid — a run of the first axis that does not fit whole, every later
axis whole — so each chunk is one aligned region of every zarr array and can be written alone.
A chunk counts as done only when ``DIR/checkpoint/<gait>_<i>.json`` holds the config hash and a
SHA-256 digest of the hash and the region's bytes, and the region read back matches it; the arrays carry
a CRC32C codec, so a torn or bit-flipped zarr chunk fails its checksum. Anything else —
truncated, flipped, foreign-config, wrong-shape — is recomputed, never used.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from ..engine.kernel import METRIC_INFO

__all__ = ["ChunkPlan", "chunk_plan", "sets_for", "ResultsStore", "STORE_NAME"]

STORE_NAME = "results.zarr"
_DONE = "checkpoint"  # beside the store (zarr warns about foreign objects inside it)


class ChunkPlan:
    """The chunks of one gait's ``M`` sets: ``ranges[i] = (lo, hi)`` flat indices, each an
    aligned block of the grid of ``shape`` (zarr chunk shape ``block``)."""

    def __init__(self, shape: tuple, chunk_size: int):
        self.shape = tuple(int(n) for n in shape)
        self.M = int(np.prod(self.shape)) if self.shape else 1
        if not self.shape:
            self.block, self.ranges = (), [(0, 1)]
            return
        # the split axis k: the first whose trailing axes (after it) fit in a chunk; a chunk
        # spans b entries of axis k, every later axis whole, one entry of every earlier axis
        n = len(self.shape)
        tails = [int(np.prod(self.shape[k + 1:])) for k in range(n)]
        k = next(k for k in range(n) if tails[k] <= chunk_size)
        b = min(self.shape[k], max(1, chunk_size // tails[k]))
        self.block = (1,) * k + (b,) + self.shape[k + 1:]
        rows = int(np.prod(self.shape[:k])) if k else 1
        self.ranges = []
        for r in range(rows):
            for j in range(0, self.shape[k], b):
                lo = (r * self.shape[k] + j) * tails[k]
                hi = (r * self.shape[k] + min(j + b, self.shape[k])) * tails[k]
                self.ranges.append((lo, hi))

    def region(self, lo: int, hi: int) -> tuple:
        """The N-D slices of the flat range ``[lo, hi)`` (one of :attr:`ranges`)."""
        if not self.shape:
            return ()
        start = np.unravel_index(lo, self.shape)
        end = np.unravel_index(hi - 1, self.shape)
        return tuple(slice(int(a), int(b) + 1) for a, b in zip(start, end))


def chunk_plan(cfg) -> ChunkPlan:
    """The chunking of a sweep's gait: grid axes as the grid, random samples as one axis."""
    if cfg.sampling == "random":
        return ChunkPlan((cfg.num_samples,), cfg.chunk_size)
    return ChunkPlan(tuple(len(a.values) for a in cfg.axes), cfg.chunk_size)


def _uniform(seed: int, stream: int, idx: np.ndarray) -> np.ndarray:
    """Counter-based uniforms in [0, 1): SplitMix64 of (seed, stream, set index) — the same value
    for a set whatever the chunk, device or process that computes it."""
    with np.errstate(over="ignore"):
        z = (np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15)
             + np.uint64(stream + 1) * np.uint64(0xD1B54A32D192ED03)
             + idx.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15))
        for _ in range(2):
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def sets_for(cfg, lo: int, hi: int) -> dict:
    """The parameter sets ``lo..hi-1`` of one gait: ``{axis name (config units): (hi-lo,)}``,
    computed from the index range alone (grid index → axis values, or the seeded counter-based
    random stream), never the whole table."""
    idx = np.arange(lo, hi, dtype=np.int64)
    if cfg.sampling == "random":
        out = {}
        for j, a in enumerate(cfg.axes):
            u = _uniform(cfg.seed, j, idx)
            if a.values is not None:
                out[a.name] = np.asarray(a.values)[np.minimum((u * len(a.values)).astype(np.int64),
                                                              len(a.values) - 1)]
            else:
                out[a.name] = a.low + (a.high - a.low) * u
        return out
    if not cfg.axes:
        return {}
    sub = np.unravel_index(idx, tuple(len(a.values) for a in cfg.axes))
    return {a.name: np.asarray(a.values, np.float64)[s] for a, s in zip(cfg.axes, sub)}


def _digest(h: str, arrays: dict) -> str:
    d = hashlib.sha256(h.encode())
    for k in sorted(arrays):
        v = np.ascontiguousarray(arrays[k])
        d.update(k.encode())
        d.update(str(v.dtype).encode())
        d.update(v.tobytes())
    return d.hexdigest()


class ResultsStore:
    """``DIR/results.zarr`` of one sweep config (hash ``h``); see the module docstring."""

    def __init__(self, path: Path, cfg, h: str, metrics: tuple, dtypes: dict):
        self.path, self.cfg, self.h, self.metrics = Path(path), cfg, h, tuple(metrics)
        self.dtypes = dtypes
        self.plan = chunk_plan(cfg)
        if cfg.sampling == "random":
            self.dims = ("gait", "sample")
        else:
            self.dims = ("gait",) + tuple(a.name for a in cfg.axes)
        self.shape = (len(cfg.gaits),) + self.plan.shape

    # -- creation -------------------------------------------------------------------------
    def open(self, attrs: dict, fresh: bool = False):
        """Open the store, (re)creating it when it is missing, of another config or shape, or
        unreadable; ``fresh`` always recreates it. Returns ``self``."""
        import zarr

        if not fresh and self._matches():
            self.group = zarr.open_group(str(self.path), mode="r+")
            self.done_dir.mkdir(exist_ok=True)
            return self
        if self.path.exists():
            shutil.rmtree(self.path)
        shutil.rmtree(self.done_dir, ignore_errors=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        g = zarr.open_group(str(tmp), mode="w")
        g.attrs.update({**attrs, "config_hash": self.h, "crabgait_store": 1})
        codecs = self._codecs()
        gaits = g.create_array("gait", shape=(len(self.cfg.gaits),), dtype=str, dimension_names=["gait"],
                               attributes={"long_name": "gait (paper's name: feet on the ground, "
                                                        "c continuous / d discontinuous)"})
        gaits[:] = np.array(self.cfg.gaits)
        if self.cfg.sampling == "random":
            n = self.cfg.num_samples
            g.create_array("sample", shape=(n,), chunks=self.plan.block, dtype="i8",
                           dimension_names=["sample"], compressors=codecs,
                           attributes={"long_name": "random sample index"})
            for a in self.cfg.axes:  # the sampled values, a coordinate along `sample`
                g.create_array(a.name, shape=(n,), chunks=self.plan.block, dtype="f8",
                               fill_value=np.nan, dimension_names=["sample"], compressors=codecs,
                               attributes=_axis_attrs(a.name))
        else:
            for a in self.cfg.axes:
                arr = g.create_array(a.name, shape=(len(a.values),), dtype="f8",
                                     dimension_names=[a.name], attributes=_axis_attrs(a.name))
                arr[:] = np.asarray(a.values, np.float64)
        chunks = (1,) + self.plan.block
        for k in self.metrics:
            dt = np.dtype(self.dtypes[k])
            fill = False if dt == bool else np.nan
            units, long = METRIC_INFO.get(k, ("", k))
            attrs_k = {"units": units, "long_name": long}
            if self.cfg.sampling == "random":
                attrs_k["coordinates"] = " ".join(a.name for a in self.cfg.axes)
            g.create_array(k, shape=self.shape, chunks=chunks, dtype=dt, fill_value=fill,
                           dimension_names=list(self.dims), compressors=codecs, attributes=attrs_k)
        os.replace(tmp, self.path)
        self.done_dir.mkdir()
        self.group = zarr.open_group(str(self.path), mode="r+")
        return self

    def open_readonly(self) -> bool:
        """Open an existing store of this config for reading; False when it is missing,
        unreadable or of another config or shape."""
        import zarr

        if not self._matches():
            return False
        self.group = zarr.open_group(str(self.path), mode="r")
        return True

    @staticmethod
    def _codecs():
        import zarr

        return [zarr.codecs.ZstdCodec(level=1), zarr.codecs.Crc32cCodec()]

    def _matches(self) -> bool:
        import zarr

        try:
            g = zarr.open_group(str(self.path), mode="r")
            if g.attrs.get("config_hash") != self.h:
                return False
            return all(k in g and tuple(g[k].shape) == self.shape for k in self.metrics)
        except Exception:  # missing, torn or foreign: made anew
            return False

    # -- chunks ---------------------------------------------------------------------------
    @property
    def done_dir(self) -> Path:
        return self.path.parent / _DONE

    def _marker(self, gi: int, ci: int) -> Path:
        return self.done_dir / f"{self.cfg.gaits[gi]}_{ci:06d}.json"

    def read_chunk(self, gi: int, ci: int) -> dict | None:
        """The metrics of a finished chunk, or ``None`` unless it is provably this config's:
        its marker names this config's hash, the region reads back (checksums) and matches the
        marker's digest."""
        lo, hi = self.plan.ranges[ci]
        m = self._marker(gi, ci)
        try:
            meta = json.loads(m.read_text())
            if meta.get("hash") != self.h or meta.get("range") != [lo, hi]:
                return None
            reg = (gi,) + self.plan.region(lo, hi)
            got = {k: np.asarray(self.group[k][reg]).reshape(-1) for k in self.metrics}
            if any(v.shape != (hi - lo,) for v in got.values()):
                return None
            if _digest(self.h, got) != meta.get("digest"):
                return None
            return got
        except Exception:  # no marker, unreadable marker, failed checksum, wrong shape
            return None

    def write_chunk(self, gi: int, ci: int, got: dict, sets: dict):
        """Write a computed chunk's region, then its marker (atomically): a chunk whose marker
        is missing is recomputed, so a crash between the two loses only that chunk."""
        lo, hi = self.plan.ranges[ci]
        reg = (slice(gi, gi + 1),) + self.plan.region(lo, hi)
        blk = tuple(s.stop - s.start for s in reg[1:])
        for k in self.metrics:
            self.group[k][reg] = np.asarray(got[k]).astype(self.dtypes[k]).reshape((1,) + blk)
        if self.cfg.sampling == "random" and gi == 0:
            self.group["sample"][lo:hi] = np.arange(lo, hi)
            for a in self.cfg.axes:
                self.group[a.name][lo:hi] = sets[a.name]
        from ..io import atomic as _atomic

        digest = _digest(self.h, {k: np.asarray(got[k]).astype(self.dtypes[k]) for k in self.metrics})
        _atomic.write_text(self._marker(gi, ci),
                           json.dumps({"hash": self.h, "range": [lo, hi], "digest": digest}))

    def clean_temporaries(self):
        for p in self.done_dir.glob(".*.tmp") if self.done_dir.is_dir() else ():
            p.unlink(missing_ok=True)
        for p in self.path.parent.glob(f".{self.path.name}.*.tmp"):
            shutil.rmtree(p, ignore_errors=True)

    def read_gait(self, gi: int, names=None) -> dict:
        """The metrics ``names`` (default: every one) of one gait, flat ``(M,)`` in the sweep's
        set order."""
        return {k: np.asarray(self.group[k][gi]).reshape(-1) for k in (names or self.metrics)}

    def finish(self, attrs: dict):
        """Record the summary attributes and consolidate the metadata (one read to open)."""
        import warnings

        import zarr

        self.group.attrs.update(attrs)
        with warnings.catch_warnings():  # "consolidated metadata is not part of the v3 spec"
            warnings.simplefilter("ignore", UserWarning)
            zarr.consolidate_metadata(str(self.path))


def _axis_attrs(name: str) -> dict:
    """An axis coordinate's CF attributes: ``units`` as the config writes them, ``long_name``."""
    from ..engine.params import config_unit, long_name

    return {"units": config_unit(name), "long_name": long_name(name)}
