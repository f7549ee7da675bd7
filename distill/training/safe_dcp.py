"""Reading a ``torch.distributed.checkpoint`` folder without running code from it.

``dcp.load`` deserialises two things with ``pickle``: the folder's ``.metadata`` (a plain
``pickle.load`` in ``FileSystemReader.read_metadata``) and each non-tensor entry of the shards
(``DefaultLoadPlanner.load_bytes``: ``torch.load(weights_only=False)``; the optimizer's
hyperparameters and parameter names are such entries). Either runs whatever a pickle asks for, so a
resume state that someone replaced would run its commands on ``--resume``. This module's reader and
planner close both:

  * ``SafeReader.read_metadata``: an allow-list unpickler (``MetadataUnpickler``) that admits only the
    classes a DCP ``.metadata`` is made of (the dataclasses of ``torch.distributed.checkpoint.metadata``
    and ``_StorageInfo``, ``torch.Size``, torch dtypes and layouts, ``pathlib`` paths); any other
    global is refused before it is called. The result must then be a ``Metadata`` whose storage
    entries name shard files of this folder (``__<rank>_<n>.distcp``; no other path, no stream transforms).
  * ``SafeLoadPlanner.load_bytes``: ``torch.load(weights_only=True)`` for the non-tensor entries.
  * ``SafeReader.read_data``: each shard file is checked against the metadata before it is read
    (present, at least as long as the entries it holds) and read on its own, so an error names the
    file; where the file is a hard link into another checkpoint (an epoch and a step checkpoint of
    the same step share their files), the error names that checkpoint too.

Every damage is a ``ResumeStateError`` (a ValueError) naming the file, every refusal a
``ResumeStateRefused`` (one of those); ``load`` turns DCP's ``CheckpointException`` (a
BaseException, raised on every rank) back into them.
"""
from __future__ import annotations

import dataclasses
import io
import os
import pathlib
import pickle
import re

import torch
import torch.distributed.checkpoint as dcp
from torch.distributed.checkpoint import metadata as _md
from torch.distributed.checkpoint._traverse import set_element
from torch.distributed.checkpoint.api import CheckpointException
from torch.distributed.checkpoint.default_planner import DefaultLoadPlanner
from torch.distributed.checkpoint.filesystem import FileSystemReader, _StorageInfo
from torch.futures import Future

__all__ = ["ResumeStateError", "ResumeStateRefused", "MetadataUnpickler", "SafeReader", "SafeLoadPlanner",
           "read_metadata", "shard_damage", "load", "hard_link_note", "METADATA_FILE"]

METADATA_FILE = ".metadata"
SHARD_NAME = re.compile(r"__(\d+)_(\d+)\.distcp")

_METADATA_CLASSES = {"Metadata", "TensorStorageMetadata", "BytesStorageMetadata", "ChunkStorageMetadata",
                     "TensorProperties", "MetadataIndex", "StorageMeta", "_MEM_FORMAT_ENCODING"}
_ALLOWED = {("torch.distributed.checkpoint.metadata", n): getattr(_md, n) for n in _METADATA_CLASSES}
_ALLOWED.update({
    ("torch.distributed.checkpoint.filesystem", "_StorageInfo"): _StorageInfo,
    ("torch", "Size"): torch.Size,
    ("torch.serialization", "_get_layout"): torch.serialization._get_layout,  # a layout by its name
    ("pathlib", "PosixPath"): pathlib.PosixPath,  # StorageMeta.checkpoint_id of the writer
    ("pathlib", "PurePosixPath"): pathlib.PurePosixPath,
    ("collections", "OrderedDict"): __import__("collections").OrderedDict,
})
_ALLOWED.update({("torch", n): v for n, v in vars(torch).items() if isinstance(v, (torch.dtype, torch.layout,
                                                                                    torch.memory_format))})


class ResumeStateError(ValueError):
    """A resume state damaged (missing, truncated, corrupt) or refused (``ResumeStateRefused``)."""


class ResumeStateRefused(ResumeStateError):
    """A resume state that holds more than data: a pickle global outside the allow-list."""


class MetadataUnpickler(pickle.Unpickler):
    """Unpickles a DCP ``.metadata``: the globals in ``_ALLOWED`` only (classes and values, none of
    which runs code when called), no persistent ids."""

    def __init__(self, file, name: str):
        super().__init__(file)
        self.name = name

    def find_class(self, module, name):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise ResumeStateRefused(f"{self.name}: refused: it refers to {module}.{name}, which is not part of a "
                                   "resume state (a .metadata this project did not write)") from None


def hard_link_note(fn: str, checkpoint: str | None) -> str:
    """'' or a sentence naming the other checkpoints of the run directory that hold ``fn`` (a file of
    the checkpoint directory ``checkpoint``) as a hard link: a damage of the file is theirs too."""
    if checkpoint is None:
        return ""
    try:
        st = os.stat(fn)
    except OSError:
        return ""
    if st.st_nlink <= 1:
        return ""
    checkpoint = os.path.abspath(checkpoint)
    rel, run_dir = os.path.relpath(os.path.abspath(fn), checkpoint), os.path.dirname(checkpoint)
    twins = []
    for name in sorted(os.listdir(run_dir)):
        other = os.path.join(run_dir, name)
        if other == checkpoint or not os.path.isdir(other):
            continue
        try:
            o = os.stat(os.path.join(other, rel))
        except OSError:
            continue
        if (o.st_ino, o.st_dev) == (st.st_ino, st.st_dev):
            twins.append(other)
    elsewhere = st.st_nlink - 1 - len(twins)
    parts = [f"{t} holds the same file (a hard link): that checkpoint is damaged alike" for t in twins]
    if elsewhere > 0:
        parts.append(f"{elsewhere} more hard link(s) to it outside {run_dir}")
    return ("; " + "; ".join(parts)) if parts else ""


def read_metadata(dcp_dir: str, checkpoint: str | None = None) -> _md.Metadata:
    """``dcp_dir/.metadata`` through ``MetadataUnpickler``, checked to be a DCP ``Metadata`` whose
    entries are in shard files of ``dcp_dir``. ``checkpoint``: the checkpoint directory holding
    ``dcp_dir`` (for ``hard_link_note``)."""
    fn = os.path.join(dcp_dir, METADATA_FILE)
    if not os.path.isfile(fn):
        raise ResumeStateError(f"{fn} is missing: the resume state is incomplete")
    try:
        with open(fn, "rb") as f:
            md = MetadataUnpickler(f, fn).load()
    except ResumeStateError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            OSError) as e:
        raise ResumeStateError(f"{fn} is not a readable DCP metadata file (truncated or corrupt?): "
                               f"{type(e).__name__}: {e}{hard_link_note(fn, checkpoint)}") from None
    if not isinstance(md, _md.Metadata) or not isinstance(md.state_dict_metadata, dict) or \
            not isinstance(md.storage_data, dict):
        raise ResumeStateError(f"{fn}: not a DCP Metadata (got {type(md).__name__}){hard_link_note(fn, checkpoint)}")
    for key, info in md.storage_data.items():
        if not isinstance(key, _md.MetadataIndex) or not isinstance(info, _StorageInfo):
            raise ResumeStateError(f"{fn}: a storage entry of type {type(info).__name__}, not _StorageInfo")
        if not isinstance(info.relative_path, str) or not SHARD_NAME.fullmatch(info.relative_path):
            raise ResumeStateError(f"{fn}: the entry {key.fqn!r} is stored in {info.relative_path!r}, which is not a "
                                   "shard file of this folder (__<rank>_<n>.distcp)")
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (info.offset, info.length)):
            raise ResumeStateError(f"{fn}: the entry {key.fqn!r} has offset {info.offset!r} and length "
                                   f"{info.length!r}, not integers >= 0")
        if info.transform_descriptors:
            raise ResumeStateError(f"{fn}: the entry {key.fqn!r} is stored through transforms "
                                   f"{info.transform_descriptors!r}, which this project never writes")
    return md


def shard_damage(dcp_dir: str, md: _md.Metadata, checkpoint: str | None = None, files=None) -> str | None:
    """Why a shard file of ``md`` (of those named in ``files``; default all) cannot hold its entries
    (missing, or shorter than the metadata says), or None."""
    ends: dict[str, int] = {}
    for info in md.storage_data.values():
        ends[info.relative_path] = max(ends.get(info.relative_path, 0), info.offset + info.length)
    for rel in sorted(ends if files is None else files):
        fn = os.path.join(dcp_dir, rel)
        if not os.path.isfile(fn):
            return f"{fn} is missing (its .metadata lists entries in it)"
        size = os.path.getsize(fn)
        if size < ends[rel]:
            return (f"{fn} is truncated: {size} bytes, its .metadata places entries up to byte {ends[rel]}"
                    f"{hard_link_note(fn, checkpoint)}")
    return None


class SafeReader(FileSystemReader):
    """``FileSystemReader`` with the allow-list metadata (read once, then the same object), no
    rank-local metadata, and shard files checked and read one at a time (errors name the file)."""

    def __init__(self, path: str, checkpoint: str | None = None):
        super().__init__(path)
        self.dcp_dir = os.fspath(path)
        self.checkpoint = checkpoint
        self._metadata = None

    def read_metadata(self, *args, **kwargs) -> _md.Metadata:
        if kwargs.get("rank") is not None:
            raise ResumeStateError(f"{self.dcp_dir}: no rank-local metadata is read (this project writes one "
                                   f"{METADATA_FILE})")
        if self._metadata is None:
            self._metadata = read_metadata(self.dcp_dir, self.checkpoint)
        if self._metadata.storage_meta is None:
            self._metadata.storage_meta = _md.StorageMeta()
        self._metadata.storage_meta.load_id = self.load_id
        return self._metadata

    def read_data(self, plan, planner):
        per_file: dict[str, list] = {}
        for item in plan.items:
            per_file.setdefault(self.storage_data[item.storage_index].relative_path, []).append(item)
        for rel, items in per_file.items():
            fn = os.path.join(self.dcp_dir, rel)
            damage = shard_damage(self.dcp_dir, self._metadata or self.read_metadata(), self.checkpoint, [rel])
            if damage:
                raise ResumeStateError(damage)
            try:
                super().read_data(dataclasses.replace(plan, items=items), planner).wait()
            except ResumeStateError as e:
                raise type(e)(f"{fn}: {e}") from None
            except Exception as e:
                first = str(e).strip().splitlines()[0] if str(e).strip() else ""
                raise ResumeStateError(f"{fn} is not a readable shard (corrupt?): {type(e).__name__}: {first}"
                                       f"{hard_link_note(fn, self.checkpoint)}") from None
        done: Future = Future()
        done.set_result(None)
        return done


class SafeLoadPlanner(DefaultLoadPlanner):
    """``DefaultLoadPlanner`` whose non-tensor entries load with ``torch.load(weights_only=True)``."""

    def load_bytes(self, read_item, value: io.BytesIO) -> None:
        fqn = read_item.dest_index.fqn
        try:
            obj = torch.load(value, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as e:
            found = re.search(r"GLOBAL (\S+)", str(e))
            what = f"it refers to {found.group(1)}" if found else f"it holds more than data ({str(e).strip()[:200]})"
            raise ResumeStateRefused(f"refused: the entry {fqn!r}: {what}, which is not part of a resume state") \
                from None
        if self.flatten_state_dict:
            set_element(self.original_state_dict, self.mappings[fqn], obj)
        else:
            self.state_dict[fqn] = obj


def _failure(e: CheckpointException, dcp_dir: str, ranks: bool) -> ResumeStateError:
    """A ``CheckpointException`` (every rank's failures) as one ``ResumeStateError``: ours first
    (they name the file), each with its rank when ``ranks``."""
    parts = []
    ours_first = sorted(e.failures.items(), key=lambda kv: (not isinstance(kv[1][0], ResumeStateError), kv[0]))
    for rank, (exc, _trace) in ours_first:
        text = str(exc).strip()
        if not isinstance(exc, ResumeStateError):
            text = (f"{dcp_dir} is not a readable resume state of this model and optimizer (another model?): "
                    f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}")
        parts.append(f"rank {rank}: {text}" if ranks else text)
    refused = any(isinstance(exc, ResumeStateRefused) for exc, _ in e.failures.values())
    return (ResumeStateRefused if refused else ResumeStateError)("; ".join(parts))


def load(state: dict, dcp_dir: str, *, no_dist: bool, checkpoint: str | None = None) -> None:
    """``dcp.load(state)`` from ``dcp_dir`` through ``SafeReader`` and ``SafeLoadPlanner``
    (collective unless ``no_dist``); every failure is a ``ResumeStateError`` naming the file
    where one is known. The metadata is read (and refused) before any shard is opened."""
    reader = SafeReader(dcp_dir, checkpoint)
    reader.read_metadata()
    try:
        dcp.load(state, storage_reader=reader, planner=SafeLoadPlanner(), no_dist=no_dist)
    except CheckpointException as e:
        raise _failure(e, dcp_dir, ranks=not no_dist) from None

