"""How a sharded store becomes visible: one interface, a folder's renames or an object store's manifest.

Both keep the same guarantees: a reader sees the previous complete store or the new complete one, never
a mix; a shard counts iff its marker exists (written after its shard), so a killed run resumes shard by
shard; a rerun of a shard writes the same bytes under the same names.

- `LocalCommit` (a folder): the store is built in a hidden partial folder beside its final path, each
  shard's files renamed in, then its marker; the finished store and its index are renamed in together
  (`shards.py`'s helpers, as before).
- `ObjectCommit` (s3://, gs://, ...: no rename there, and `mv` is copy + delete): each run writes under
  a version prefix `<store>/v/<version>/` at the final keys, markers in `.committed/`, then the arrays'
  and the group's metadata and the index; one object written last, `<store>/manifest.json`, is the commit.
  Readers open through the manifest and never list. The manifest is written conditionally (If-Match on
  the ETag it had when the run started, If-None-Match when there was none): a second writer that
  committed meanwhile makes this write fail, and the run says so instead of overwriting. Versions that
  neither the new nor the previous manifest names are deleted after the commit (a reader of the previous
  version keeps it for a whole stage's time).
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
from capsprep.pipeline.store import atomic, location, shards

MANIFEST = "manifest.json"
# Schemes whose manifest write is conditional here (If-Match / If-None-Match, tested against an S3 endpoint).
# GCS's equivalent is a generation match, which gcsfs's writes do not take (only "create if absent"): a store
# published there could overwrite another writer's commit unseen, so publishing is refused instead.
CONDITIONAL = ("s3", "s3a")
PENDING = "pending.json"  # before markers were per run: one killed run's version, still read (and collected)
# One marker per run that is building a version, `pending/<its version>.json`, written before the version's first
# object: a killed run's successor resumes it, and a publishing run's collection keeps every version one names.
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
    url: str  # the version prefix, e.g. s3://bucket/out/render/train.zarr/v/<version>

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
    from zarr.storage import FsspecStore

    # zarr makes its own asynchronous filesystem, on its own event loop (one made for fsspec's loop fails there)
    store = FsspecStore.from_url(url, read_only=mode == "r", storage_options={"use_listings_cache": False})
    return zarr.open_group(store, mode=mode)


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
class ObjectCommit(StoreCommit):
    store: str  # e.g. s3://bucket/out/render/train.zarr
    index_dir: str  # e.g. s3://bucket/out/render/train.index: one index object per version
    _etag: str | None = None  # the manifest's, as this run found it
    _marker: str | None = None  # this run's pending marker (a key under the store)

    def _fs(self):
        return location.filesystem(self.store)

    def _read(self, name: str) -> tuple[dict | None, str | None]:
        fs, path = self._fs()
        try:
            info = fs.info(f"{path}/{name}", refresh=True)
            return json.loads(fs.cat_file(f"{path}/{name}")), info.get("ETag")
        except FileNotFoundError:
            return None, None
        except ValueError:
            raise CapsprepError(f"{self.store}/{name} is not valid JSON: not ours to replace; remove it") from None

    def up_to_date(self, inputs_hash: str, overwrite: bool, config: dict | None = None) -> bool:
        scheme = location.scheme(self.store)
        if scheme not in CONDITIONAL:
            raise CapsprepError(f"{self.store}: a sharded store is published on {scheme}:// only with a conditional "
                                f"write of its manifest, built for {', '.join(s + '://' for s in CONDITIONAL)} (and "
                                f"S3-compatible stores); write it to one of those or to a folder")
        manifest, self._etag = self._read(MANIFEST)
        if manifest is None or overwrite:
            return False
        if manifest.get("inputs_hash") != inputs_hash:
            raise shards.other_inputs(self.store, manifest, None)  # the manifest records no options
        return True

    def _markers(self) -> list[tuple[str, dict]]:
        """(key, {"prefix", "inputs_hash"}) of every run's pending marker, the old single one's included."""
        fs, path = self._fs()
        try:
            keys = [k.rsplit("/", 1)[-1] for k in fs.ls(f"{path}/{MARKERS}", detail=False, refresh=True)]
        except FileNotFoundError:
            keys = []
        found = []
        for key in [f"{MARKERS}/{k}" for k in sorted(keys) if k.endswith(".json")] + [PENDING]:
            rec, _ = self._read(key)
            if rec is not None:
                location.join_read(self.store, str(rec.get("prefix", "")), f"the pending prefix in {self.store}/{key}")
                found.append((key, rec))
        return found

    def _step(self, point: str) -> None:
        """Where the collection's order matters (tests interleave a second writer here); nothing by default."""

    def open(self, inputs_hash: str, overwrite: bool, create: Callable[[Path], None]) -> Partial:
        fs, path = self._fs()
        markers = self._markers()
        for key, rec in markers:
            if rec.get("inputs_hash") == inputs_hash and not overwrite:
                self._marker = key
                return ObjectPartial(location.join(self.store, rec["prefix"]))  # resume the killed run's version
        for key, _ in markers:  # a killed run's (a live one's commit is refused: the manifest it read will change)
            fs.rm_file(f"{path}/{key}")
        prefix = f"v/{uuid.uuid4().hex}"
        part = ObjectPartial(location.join(self.store, prefix))
        # the marker before the version's first object: a collection that lists the version lists the marker too
        self._marker = f"{MARKERS}/{prefix[2:]}.json"
        fs.pipe_file(f"{path}/{self._marker}", json.dumps({"prefix": prefix, "inputs_hash": inputs_hash}).encode())
        with tempfile.TemporaryDirectory(prefix="capsprep-meta-") as tmp:
            create(Path(tmp) / "store")
            local = Path(tmp) / "store"
            for f in sorted(p for p in local.rglob("*") if p.is_file()):  # the metadata: zarr.json files only
                fs.put_file(str(f), f"{path}/{prefix}/{f.relative_to(local).as_posix()}")
        return part

    def publish(self, partial: Partial, write_index: Callable[[Path | str], None]) -> str:
        assert isinstance(partial, ObjectPartial)
        fs, path = self._fs()
        prefix = partial.url[len(self.store) + 1:]
        if self._read(MANIFEST)[1] != self._etag:  # the conditional write below decides; this says it early
            raise self._refused()
        attrs = dict(partial.group().attrs)
        index = location.join(self.index_dir, f"{attrs['store_id']}.parquet")
        write_index(index)
        manifest = {"store_id": attrs["store_id"], "prefix": prefix, "index": index.rsplit("/", 1)[-1],
                    "schema_version": attrs.get("schema_version"), "inputs_hash": attrs.get("inputs_hash")}
        previous, _ = self._read(MANIFEST)
        cond = {"IfMatch": self._etag} if self._etag else {"IfNoneMatch": "*"}
        try:
            fs.pipe_file(f"{path}/{MANIFEST}", json.dumps(manifest, sort_keys=True).encode(), **cond)
        except (FileExistsError, OSError) as e:
            if "pre-condition" in str(e) or isinstance(e, FileExistsError):
                raise self._refused() from None
            raise
        self._step("published")
        # The versions first, then the markers: a version listed now had its marker written before it, so a run
        # that started building meanwhile is named by a marker read after; one that starts later is not listed.
        versions = self._versions()
        self._step("listed")
        building = {rec["prefix"] for key, rec in self._markers() if key != self._marker}
        self._step("markers")
        self._gc(versions, keep={prefix, (previous or {}).get("prefix"), *building},
                 keep_index={manifest["index"], (previous or {}).get("index")})
        if self._marker is not None and fs.exists(f"{path}/{self._marker}"):
            fs.rm_file(f"{path}/{self._marker}")
        return self.store

    def _refused(self) -> CapsprepError:
        return CapsprepError(f"{self.store} was committed by another writer while this run built it: nothing of "
                             f"this run was published; rerun to build on theirs")

    def _versions(self) -> list[str]:
        fs, path = self._fs()
        try:
            return fs.ls(f"{path}/v", detail=False, refresh=True)
        except FileNotFoundError:
            return []

    def _gc(self, versions: list[str], keep: set, keep_index: set) -> None:
        """Of `versions`, those neither manifest nor a building run names: an older run's, or a killed run's."""
        fs, path = self._fs()
        for v in versions:
            if f"v/{v.rsplit('/', 1)[-1]}" not in keep:
                fs.rm(v, recursive=True)
        ipath = location.filesystem(self.index_dir)[1]
        try:
            indexes = fs.ls(ipath, detail=False, refresh=True)
        except FileNotFoundError:
            indexes = []
        for i in indexes:
            if i.rsplit("/", 1)[-1] not in keep_index:
                fs.rm_file(i)


def read_manifest(store: str) -> dict | None:
    """The manifest of a store on an object store (None when there is none: never published)."""
    fs, path = location.filesystem(store)
    try:
        return json.loads(fs.cat_file(f"{path}/{MANIFEST}"))
    except FileNotFoundError:
        return None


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
