"""A dataset's work folder, ``<out_dir>.work``: the finished chunks of a run, each one file written
whole or not at all, next to ``work.json`` (the dataset version, grid fingerprint, config and sampling
settings that made them); a run with the same manifest resumes from them, one with another is refused
or, on request, starts afresh."""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

import numpy as np

from gridrl.scenarios.dataset_arrays import Arrays
from gridrl.scenarios.dataset_config import Chunk, DatasetResumeError

log = logging.getLogger("gridrl.scenarios.dataset")  # the dataset pipeline's messages, under one name


def work_dir_of(out_dir: str | Path) -> Path:
    """The work folder of a dataset folder: ``<out_dir>.work``, next to it."""
    out_dir = Path(out_dir)
    return out_dir.with_name(out_dir.name + ".work")


def open_work_dir(work_dir: Path, manifest: dict, plan: list[Chunk], restart: bool) -> set[int]:
    """Create the work folder, or reuse one made by the same manifest; returns the finished chunks."""
    if work_dir.exists():
        try:
            made = json.loads((work_dir / "work.json").read_text())
        except (OSError, ValueError):
            made = {}
        if made != manifest:
            differing = _manifest_diff(made, manifest)
            if not restart:
                raise DatasetResumeError(
                    f"{work_dir}: unfinished dataset made by another {differing}; delete that folder, or run "
                    f"with restart=true to discard it and start afresh"
                )
            log.warning("%s: made by another %s: discarded, starting afresh", work_dir, differing)
            shutil.rmtree(work_dir)
    if not work_dir.exists():
        tmp = work_dir.with_name(work_dir.name + f".tmp{os.getpid()}")
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        (tmp / "work.json").write_text(json.dumps(manifest, indent=1))
        os.replace(tmp, work_dir)
        return set()
    for stale in work_dir.glob(".chunk_*.tmp*"):  # a chunk being written when the run was killed
        stale.unlink()
    done = {c.index for c in plan if chunk_is_done(work_dir, c)}
    if done:
        log.warning("%s: resuming, %d of %d chunks already done", work_dir, len(done), len(plan))
    return done


def _manifest_diff(made: dict, wanted: dict) -> str:
    if not made:
        return "run (no readable work.json)"
    if made.get("version") != wanted["version"]:
        return f"dataset version ({made.get('version')}, this one is {wanted['version']})"
    if made.get("fingerprint") != wanted["fingerprint"] or made.get("grid") != wanted["grid"]:
        return (
            f"grid ({made.get('grid')} {made.get('fingerprint')}, this one is {wanted['grid']} {wanted['fingerprint']})"
        )
    if made.get("scenario") != wanted["scenario"]:
        return f"scenario ({made.get('scenario')}, this one is {wanted['scenario']})"
    old, new = made.get("config", {}), wanted["config"]
    keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    return "config (" + ", ".join(f"{k}={old.get(k)!r}, now {new.get(k)!r}" for k in keys) + ")"


def _chunk_file(work_dir: Path, index: int) -> Path:
    return work_dir / f"chunk_{index:06d}.bin"


def write_chunk(work_dir: Path, chunk: Chunk, parts: dict[str, Arrays], stats: dict) -> None:
    """Write a finished chunk whole, as one file: an 8-byte header length, a JSON header (stats, and
    per array its part, key, dtype, shape and byte range), the raw bytes; into a temporary file,
    renamed into place at the end."""
    final = _chunk_file(work_dir, chunk.index)
    tmp = work_dir / f".{final.name}.tmp{os.getpid()}"
    arrays, fields, offset = [], [], 0
    for name, part in parts.items():
        for key, value in part.items():
            array = np.ascontiguousarray(value)
            fields.append([name, list(key), array.dtype.str, list(array.shape), offset, array.nbytes])
            arrays.append(array)
            offset += array.nbytes
    header = json.dumps({"stats": stats, "fields": fields, "bytes": offset}).encode()
    with open(tmp, "wb") as f:
        f.write(len(header).to_bytes(8, "little"))
        f.write(header)
        for array in arrays:
            f.write(array.data)
    os.replace(tmp, final)


def _chunk_header(file: Path) -> tuple[dict, int]:
    """A chunk file's header and where its data start; ValueError if the file is not whole."""
    with open(file, "rb") as f:
        length = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(length))
    if file.stat().st_size != 8 + length + header["bytes"]:
        raise ValueError(f"{file}: truncated")
    return header, 8 + length


def read_chunk(work_dir: Path, chunk: Chunk) -> tuple[dict[str, Arrays], dict]:
    """The parts and stats of a chunk file."""
    file = _chunk_file(work_dir, chunk.index)
    header, start = _chunk_header(file)
    with open(file, "rb") as f:
        f.seek(start)
        data = bytearray(f.read())
    parts: dict[str, Arrays] = {}
    for name, key, dtype, shape, offset, nbytes in header["fields"]:
        array = np.frombuffer(data, dtype=dtype, count=nbytes // np.dtype(dtype).itemsize, offset=offset)
        parts.setdefault(name, {})[tuple(key)] = array.reshape(shape)
    return parts, header["stats"]


def chunk_is_done(work_dir: Path, chunk: Chunk) -> bool:
    """A whole chunk file holding what ``chunk`` asks for (not one left by another plan)."""
    try:
        stats = _chunk_header(_chunk_file(work_dir, chunk.index))[0]["stats"]
    except (OSError, ValueError, KeyError):
        return False
    return all(stats.get(k) == getattr(chunk, k) for k in ("index", "start", "size", "label_from"))
