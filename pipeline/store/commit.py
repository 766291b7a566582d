"""How a sharded store becomes visible: one interface, a folder's renames or an Icechunk repository's commit.

Both keep the same guarantees: a reader sees the previous complete store or the new complete one, never
a mix; a shard counts iff its marker exists (written after its shard), so a killed run resumes shard by
shard; a rerun of a shard writes the same bytes under the same names.

- `LocalCommit` (a folder): the store is built in a hidden partial folder beside its final path, each
  shard's files renamed in, then its marker; the finished store and its index are renamed in together
  (`shards.py`'s helpers, as before).
- `RepoCommit` (s3://, az://, gs://: no rename there, and `mv` is copy + delete): the store is an Icechunk repository
  (`repository.py`), whose commit on `main` is the publish and whose conflict detection refuses a second
  writer; the shards are staged as plain objects first, so that workers anywhere write them and a killed run
  resumes them.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zarr

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import atomic, location, repository, shards

# One marker per run that is staging a version, `<store>.staging/pending/<run>.json`, written before the staging's
# first object: a killed run's successor resumes it.
MARKERS = "pending"


class Partial(ABC):
    """A store being built, as a shard's worker sees it (picklable: sent to forked and Dask workers)."""

    @abstractmethod
    def scratch(self) -> Path:
        """A folder for a worker's private copy of its shard (renamable into the store, for a folder)."""

    @abstractmethod
    def array_meta(self, name: str) -> bytes:
        """The zarr.json of one array of the store."""

    @abstractmethod
    def put(self, name: str, key: str, src: Path | None) -> None:
        """Chunk file `key` of array `name` from `src`; None: the chunk is all fill, so absent."""

    @abstractmethod
    def mark(self, shard: int, rows: int) -> None:
        """Shard `shard` counts as committed from now on."""

    @abstractmethod
    def committed(self, n_shards: int) -> set[int]: ...

    @abstractmethod
    def group(self, mode: str = "r") -> zarr.Group: ...

    def check_visible(self) -> None:  # noqa: B027 (an object store is reached by URL: nothing to check)
        """Refuse a worker that cannot reach the store."""


@dataclass(frozen=True)
class LocalPartial(Partial):
    root: Path

    def scratch(self) -> Path:
        return self.root

    def array_meta(self, name: str) -> bytes:
        return (self.root / name / "zarr.json").read_bytes()

    def put(self, name: str, key: str, src: Path | None) -> None:
        dst = self.root / name / key
        if src is not None:
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
        elif dst.exists():
            dst.unlink()

    def mark(self, shard: int, rows: int) -> None:
        # created by rename: a marker is there whole or not at all
        fd, tmp = atomic.new_file(self.root, f"{shards.TMP_PREFIX}marker-")
        with os.fdopen(fd, "w") as f:
            f.write(str(rows))
        os.replace(tmp, self.root / shards.COMMITTED / str(shard))

    def committed(self, n_shards: int) -> set[int]:
        return shards.committed(self.root, n_shards)

    def group(self, mode: str = "r") -> zarr.Group:
        return zarr.open_group(self.root, mode=mode)

    def check_visible(self) -> None:
        if not self.root.is_dir():
            import socket

            raise CapsprepError(f"worker {socket.gethostname()} cannot see {self.root}: the workers must see the "
                                f"output folder at the same path (a shared filesystem), or write to a bucket "
                                f"(--out s3://...)")


@dataclass(frozen=True)
class ObjectPartial(Partial):
    url: str  # the run's staging prefix, e.g. s3://bucket/out/render/train.staging/<run>

    def scratch(self) -> Path:
        return Path(tempfile.gettempdir())

    def _fs(self):
        return location.filesystem(self.url)

    def array_meta(self, name: str) -> bytes:
        fs, path = self._fs()
        return fs.cat_file(f"{path}/{name}/zarr.json")

    def put(self, name: str, key: str, src: Path | None) -> None:
        fs, path = self._fs()
        if src is not None:
            fs.put_file(str(src), f"{path}/{name}/{key}")  # one object: visible whole or not at all
        else:
            try:
                fs.rm_file(f"{path}/{name}/{key}")
            except FileNotFoundError:
                pass

    def mark(self, shard: int, rows: int) -> None:
        fs, path = self._fs()
        fs.pipe_file(f"{path}/{shards.COMMITTED}/{shard}", str(rows).encode())

    def committed(self, n_shards: int) -> set[int]:
        fs, path = self._fs()
        # the only listing: of this run's own markers, each written after its shard (S3 and GCS list
        # consistently after a write)
        try:
            names = fs.ls(f"{path}/{shards.COMMITTED}", detail=False, refresh=True)
        except FileNotFoundError:
            return set()
        have = {n.rsplit("/", 1)[-1] for n in names}
        return {i for i in range(n_shards) if str(i) in have}

    def group(self, mode: str = "r") -> zarr.Group:
        return open_group_url(self.url, mode)


def open_group_url(url: str, mode: str = "r") -> zarr.Group:
    return zarr.open_group(location.zarr_store(url, read_only=mode == "r"), mode=mode)


class StoreCommit(ABC):
    """The lifecycle of one sharded store: up to date? -> open (or resume) a partial -> publish."""

    @abstractmethod
    def up_to_date(self, inputs_hash: str, overwrite: bool, config: dict | None = None) -> bool:
        """True when the published store is complete and made from these inputs; raises when it is another
        config's (naming the options of `config` that differ, where the store records its own)."""

    @abstractmethod
    def open(self, inputs_hash: str, overwrite: bool, create: Callable[[Path], None]) -> Partial: ...

    @abstractmethod
    def publish(self, partial: Partial, write_index: Callable[[Path | str], None]) -> str:
        """Make the finished partial the store (with its index, written by `write_index` to the path it is
        given); returns the store's published location."""


@dataclass
class LocalCommit(StoreCommit):
    final: Path
    partial: Path
    index: Path
    pending_index: Path

    def up_to_date(self, inputs_hash: str, overwrite: bool, config: dict | None = None) -> bool:
        return shards.check_final(self.final, self.index, self.pending_index, inputs_hash, overwrite, config)

    def open(self, inputs_hash: str, overwrite: bool, create: Callable[[Path], None]) -> Partial:
        shards.open_partial(self.partial, inputs_hash, overwrite, create)
        return LocalPartial(self.partial.resolve())

    def publish(self, partial: Partial, write_index: Callable[[Path | str], None]) -> str:
        write_index(self.pending_index)
        shards.swap_in(self.partial, self.final, self.pending_index, self.index)
        return str(self.final)


@dataclass
class RepoCommit(StoreCommit):
    """An object store's sharded store: an Icechunk repository (`repository.py`), published by one commit.

    The shards are staged first as plain objects under `<store>.staging/<run>/` (`ObjectPartial`: a worker
    anywhere, forked or on Dask, puts its own shard files and marker, and a killed run's successor resumes them
    by its marker `<store>.staging/pending/<run>.json`). The publish copies the staged objects into one session
    on `main` and commits it: the commit is refused when `main` moved since this run started (a second writer
    committed meanwhile), and nothing of this run is visible then. A run deletes only its own staging; the
    versions and their indexes (`<index_dir>/<store_id>.parquet`) are all kept, each readable by its snapshot."""

    store: str  # the repository, e.g. s3://bucket/out/render/train.zarr
    index_dir: str  # e.g. s3://bucket/out/render/train.index: one index object per version
    _tip: str | None = None  # main's snapshot as this run found it
    _started: bool = False
    _marker: str | None = None  # this run's pending marker (a key under the staging prefix)

    @property
    def staging(self) -> str:
        return location.with_suffix(self.store, ".staging")

    def _fs(self):
        return location.filesystem(self.staging)

    def _start(self) -> None:
        if not self._started:
            repository.storage(self.store)  # another scheme is refused before any work
            self._tip, self._started = repository.tip(self.store), True

    def up_to_date(self, inputs_hash: str, overwrite: bool, config: dict | None = None) -> bool:
        self._start()
        attrs = repository.published_attrs(self.store)
        if attrs is None or overwrite:
            return False
        if attrs.get("inputs_hash") != inputs_hash:
            raise shards.other_inputs(self.store, attrs, config)
        return location.is_file(index_object(self.index_dir, attrs))

    def _markers(self) -> list[tuple[str, dict]]:
        """(key, {"prefix", "inputs_hash"}) of every staging run's marker."""
        fs, path = self._fs()
        try:
            keys = sorted(k.rsplit("/", 1)[-1] for k in fs.ls(f"{path}/{MARKERS}", detail=False, refresh=True))
        except FileNotFoundError:
            keys = []
        found = []
        for key in (f"{MARKERS}/{k}" for k in keys if k.endswith(".json")):
            try:
                rec = json.loads(fs.cat_file(f"{path}/{key}"))
            except (FileNotFoundError, ValueError):
                continue  # removed meanwhile, or not ours
            if isinstance(rec, dict) and isinstance(rec.get("prefix"), str):
                location.join_read(self.staging, rec["prefix"], f"the staging prefix in {self.staging}/{key}")
                found.append((key, rec))
        return found

    def open(self, inputs_hash: str, overwrite: bool, create: Callable[[Path], None]) -> Partial:
        self._start()
        fs, path = self._fs()
        if not overwrite:
            for key, rec in self._markers():
                if rec.get("inputs_hash") == inputs_hash:
                    self._marker = key
                    return ObjectPartial(location.join(self.staging, rec["prefix"]))  # resume a killed run
        prefix = uuid.uuid4().hex
        # the marker before the staging's first object: a rerun finds whatever this run staged
        self._marker = f"{MARKERS}/{prefix}.json"
        fs.pipe_file(f"{path}/{self._marker}", json.dumps({"prefix": prefix, "inputs_hash": inputs_hash}).encode())
        with tempfile.TemporaryDirectory(prefix="capsprep-meta-") as tmp:
            create(Path(tmp) / "store")
            local = Path(tmp) / "store"
            for f in sorted(p for p in local.rglob("*") if p.is_file()):  # the metadata: zarr.json files only
                fs.put_file(str(f), f"{path}/{prefix}/{f.relative_to(local).as_posix()}")
        return ObjectPartial(location.join(self.staging, prefix))

    def publish(self, partial: Partial, write_index: Callable[[Path | str], None]) -> str:
        import icechunk

        assert isinstance(partial, ObjectPartial)
        self._start()
        fs, _ = self._fs()
        repo = repository.open_repository(self.store, create=True)
        session = repo.writable_session(repository.BRANCH)
        if self._tip is not None and session.snapshot_id != self._tip or \
                self._tip is None and repository.published(self.store) is not None:
            raise self._refused()  # the commit below would refuse too; this says it before the copy
        root = location.filesystem(partial.url)[1]
        keys = [k[len(root) + 1:] for k in fs.find(root) if not k[len(root) + 1:].startswith(shards.COMMITTED)]
        zarr.open_group(session.store, mode="w")  # the previous version's arrays out of this one (kept in its own)
        meta = sorted((k for k in keys if k.rsplit("/", 1)[-1] == "zarr.json"), key=lambda k: (k.count("/"), k))
        chunks = sorted(set(keys) - set(meta))
        for batch in [meta, *(chunks[lo:lo + STAGED_BATCH] for lo in range(0, len(chunks), STAGED_BATCH))]:
            got = fs.cat([f"{root}/{k}" for k in batch])  # the group before its arrays, an array before its chunks
            repository.put_objects(session, {k: got[f"{root}/{k}"] for k in batch})
        attrs = dict(zarr.open_group(session.store, mode="r").attrs)
        write_index(index_object(self.index_dir, attrs))
        try:
            session.commit(f"capsprep: store {attrs['store_id']} (inputs {str(attrs.get('inputs_hash'))[:16]})")
        except icechunk.ConflictError:
            raise self._refused() from None
        fs.rm(root, recursive=True)
        if self._marker is not None:
            fs.rm_file(f"{self._fs()[1]}/{self._marker}")
        return self.store

    def _refused(self) -> CapsprepError:
        return CapsprepError(f"{self.store} was committed by another writer while this run built it: nothing of "
                             f"this run was published; rerun to build on theirs")


STAGED_BATCH = 64  # staged objects copied per request batch: a few shards' files in memory at a time


def index_object(index_dir: str, attrs: dict) -> str:
    """The index of the version whose group attributes are `attrs`, under `index_dir`."""
    return location.join_read(index_dir, f"{attrs.get('store_id')}.parquet", f"the store_id of {index_dir}'s store")


def commit_shard(partial: Partial, shard: int, lo: int, arrays: dict, order) -> None:
    """Write rows lo.. of each array (in `order`: the biggest last) and commit them as shard `shard`: each
    array's shard is written into a private temporary copy, its file put at its final name, then the marker."""
    from capsprep.pipeline.errors import located

    tmp = atomic.private_dir(partial.scratch(), f"{shards.TMP_PREFIX}{shard}-")  # new, ours alone
    order = list(order)
    try:
        keys = {}
        for name in order:
            (tmp / name).mkdir(parents=True)
            atomic.write_new(tmp / name / "zarr.json", partial.array_meta(name))
            # Every chunk is written, none compared with the fill value first: that comparison (zarr
            # makes it per inner chunk unless told not to, and open_array's config= does not tell it)
            # cost more than compressing (measured: 270 vs 43 us per render sample).
            with zarr.config.set({"array.write_empty_chunks": True}):
                arr = zarr.open_array(tmp / name, mode="r+")
            arr[lo:lo + len(arrays[name])] = arrays[name]
            keys[name] = arr.metadata.encode_chunk_key((shard,) + (0,) * (arr.ndim - 1))
        for name in order:
            src = tmp / name / keys[name]
            partial.put(name, keys[name], src if src.is_file() else None)  # zarr skips all-fill chunks
        partial.mark(shard, len(arrays[order[0]]))
    except OSError as e:  # zarr's store errors carry no path: name the shard being written
        raise located(e, tmp) from e
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
