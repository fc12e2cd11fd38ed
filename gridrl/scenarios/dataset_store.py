"""A dataset on disk and in memory: the train and test splits assembled from its chunks (streamed
chunk by chunk into memmaps, or in memory), and the dataset folder (``train/``, ``test/`` memmaps and
``meta.json``) saved and loaded."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from gridrl.scenarios.dataset_arrays import Arrays, to_tensordict
from gridrl.scenarios.dataset_config import (
    DATASET_VERSION,
    EXTRA_LABELS,
    Chunk,
    DatasetConfig,
    DatasetConfigError,
    chunk_plan,
)

#: a chunk's parts ("samples", and the labels it has) from the chunk
PartsOf = Callable[[Chunk], dict[str, Arrays]]


def _leaves(td: TensorDict) -> list[tuple[str, ...]]:
    return [k if isinstance(k, tuple) else (k,) for k in td.keys(include_nested=True, leaves_only=True)]


def _split_template(config: DatasetConfig, split: str, parts_of: PartsOf) -> TensorDict:
    """One row holding every field of ``split``: the samples' fields and its labels (``config.labels``)."""
    plan = chunk_plan(config)
    first = {k: v[:1] for k, v in parts_of(plan[0])["samples"].items()}
    names = config.labels(split)[1:]
    if names:
        parts = parts_of(next(c for c in plan if c.label_from < c.size))
        for name in names:
            first.update({(name,) + k: v[:1] for k, v in parts[name].items()})
    return to_tensordict(first, 1)


def assemble(config: DatasetConfig, parts_of: PartsOf, dest: Path | None) -> tuple[TensorDict, TensorDict]:
    """The train and test splits from the chunks (``parts_of(chunk)`` -> its parts), written into
    memmaps under ``dest`` (``dest/train``, ``dest/test``) one chunk at a time, or in memory."""
    n_train = config.n_snapshots - config.test_size
    splits, leaves, files = {}, {}, {}
    for split, n in (("train", n_train), ("test", config.test_size)):
        shaped = _split_template(config, split, parts_of).expand(n)
        splits[split] = shaped.memmap_like(dest / split) if dest is not None else shaped.apply(torch.clone)
        leaves[split] = {key: splits[split].get(key) for key in _leaves(splits[split])}
        if dest is not None:  # written with pwrite: several times faster than through the memory map
            files[split] = {k: os.open(t.filename, os.O_WRONLY) for k, t in leaves[split].items() if t.numel()}
    try:
        _fill(config, parts_of, leaves, files)
    finally:
        for fds in files.values():
            for fd in fds.values():
                os.close(fd)
    return splits["train"], splits["test"]


def _fill(config: DatasetConfig, parts_of: PartsOf, leaves: dict, files: dict) -> None:
    """Copy every chunk's rows into the splits' leaves (``files``: their open files, when on disk)."""
    n_train = config.n_snapshots - config.test_size
    for chunk in chunk_plan(config):
        parts = parts_of(chunk)
        for split, lo, hi, offset in (
            ("train", chunk.start, min(chunk.stop, n_train), 0),
            ("test", max(chunk.start, n_train), chunk.stop, n_train),
        ):
            if hi <= lo:
                continue
            r0, r1 = lo - chunk.start, hi - chunk.start  # rows within the chunk
            t0, t1 = lo - offset, hi - offset  # rows within the split
            for key, target in leaves[split].items():
                if key[0] in EXTRA_LABELS:
                    label = parts.get(key[0])
                    if label is None or r0 < chunk.label_from:
                        raise RuntimeError(f"chunk {chunk.index}: {split} rows {r0}..{r1} have no {key[0]} labels")
                    source = label[key[1:]][r0 - chunk.label_from : r1 - chunk.label_from]
                else:
                    source = parts["samples"][key][r0:r1]
                source = np.ascontiguousarray(source)
                if split in files:
                    if source.size:
                        _pwrite_all(files[split][key], source, t0 * source[:1].nbytes)
                else:
                    target[t0:t1] = torch.from_numpy(source)


def _pwrite_all(fd: int, array: np.ndarray, offset: int) -> None:
    view = memoryview(array).cast("B")
    while len(view):
        written = os.pwrite(fd, view, offset)
        view, offset = view[written:], offset + written


def save_dataset(out_dir: Path, train: TensorDict, test: TensorDict, meta: dict) -> None:
    """Write ``train/``, ``test/`` memmaps and ``meta.json``; the folder appears whole or not at all."""
    out_dir = Path(out_dir)
    tmp = out_dir.with_name(out_dir.name + f".tmp{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    train.memmap(tmp / "train")
    test.memmap(tmp / "test")
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)


def load_dataset(path: str | Path) -> tuple[TensorDict, TensorDict, dict]:
    """Read a dataset written by ``save_dataset`` or ``make_dataset`` (memory-mapped)."""
    path = Path(path)
    meta_file = path / "meta.json"
    if not meta_file.is_file():
        raise FileNotFoundError(f"{path}: not a gridrl dataset (no meta.json)")
    meta = json.loads(meta_file.read_text())
    if meta.get("version") != DATASET_VERSION:
        raise DatasetConfigError(
            f"{path}: dataset version {meta.get('version')} is not {DATASET_VERSION}; regenerate it"
        )
    return TensorDict.load_memmap(path / "train"), TensorDict.load_memmap(path / "test"), meta
