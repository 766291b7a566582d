"""A sharded store on an object store is an Icechunk repository (https://icechunk.io): its transactions, not ours.

Icechunk keeps a Zarr 3 store on S3, Azure or GCS as immutable snapshots, with a branch `main` that a commit
moves only when nobody moved it first (a conflict otherwise). So:
- **publishing** a store is one commit on `main` (`commit.RepoCommit`); a second writer that committed meanwhile
  makes ours fail, and nothing of ours is visible;
- **a reader pins** the snapshot it opened (`pin`: the store's URL and the snapshot id in one string, which
  crosses forks and processes as the version to read), so what is published after never reaches it;
- **older versions** stay readable by their snapshot id (`open_pinned(pin(url, id))`) until the repository's
  snapshots are expired, which no stage of ours does.

Credentials and the endpoint come from each cloud's own environment and files, as for fsspec (`location.py`):
AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID, a profile; AZURE_STORAGE_CONNECTION_STRING, or AZURE_STORAGE_ACCOUNT_NAME
and its key; none is ever in our arguments or outputs.
"""

from __future__ import annotations

import asyncio
import itertools
import os

import zarr

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import location

BRANCH = "main"
PIN = "#snapshot="  # url + PIN + snapshot id: a published version, as `version_of` gives it to readers
S3, AZURE, GCS = location.S3, location.AZURE, location.GCS
# built here for each; tested against S3 (moto's server) and Azure (Azurite), GCS only up to Icechunk's own client
# (no emulator on the registry serves the XML API that it talks: docs/object-storage.md)
SCHEMES = (*S3, *AZURE, *GCS)


def storage(url: str):
    """The Icechunk storage of a repository URL (s3://bucket/prefix, az://container/prefix, gs://bucket/prefix)."""
    sch = location.scheme(url)
    if sch not in SCHEMES:
        raise CapsprepError(f"{url}: a sharded store on an object store is an Icechunk repository, built here for "
                            f"{', '.join(s + '://' for s in SCHEMES)} (and S3-compatible stores); write it to one "
                            f"of those or to a folder")
    bucket, _, prefix = url.split("://", 1)[1].partition("/")
    make = _s3 if sch in S3 else _azure if sch in AZURE else _gcs
    return make(bucket, prefix.strip("/"))


def _s3(bucket: str, prefix: str):
    import icechunk

    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    region = os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION")
    # an endpoint of one's own (MinIO, Ceph, moto) is addressed by path, as fsspec's s3fs does
    return icechunk.s3_storage(bucket=bucket, prefix=prefix, from_env=True, endpoint_url=endpoint, region=region,
                               allow_http=bool(endpoint and endpoint.startswith("http://")),
                               force_path_style=endpoint is not None)


def _gcs(bucket: str, prefix: str):
    """Google Cloud Storage, with the credentials as gcsfs (fsspec) and Google's SDKs take them:
    GOOGLE_APPLICATION_CREDENTIALS, or the environment's identity (a VM's, a workload's)."""
    import icechunk

    return icechunk.gcs_storage(bucket=bucket, prefix=prefix, from_env=True)


def _azure(container: str, prefix: str):
    """Azure Blob storage, with the account and its credential as adlfs (fsspec) takes them: a connection string
    (AZURE_STORAGE_CONNECTION_STRING: an emulator's or a storage account's), or AZURE_STORAGE_ACCOUNT_NAME with a
    key, a SAS token or the environment's identity."""
    import icechunk

    conn = dict(part.split("=", 1) for part in os.environ.get("AZURE_STORAGE_CONNECTION_STRING", "").split(";")
                if "=" in part)
    account = conn.get("AccountName") or os.environ.get("AZURE_STORAGE_ACCOUNT_NAME")
    if not account:
        raise CapsprepError(f"az://{container}: no storage account named (set AZURE_STORAGE_ACCOUNT_NAME, or "
                            f"AZURE_STORAGE_CONNECTION_STRING)")
    config = {}
    if endpoint := conn.get("BlobEndpoint"):  # an emulator's or a private endpoint
        config = {"azure_endpoint": endpoint, "azure_allow_http": str(endpoint.startswith("http://")).lower()}
    key, sas = conn.get("AccountKey"), conn.get("SharedAccessSignature")
    return icechunk.azure_storage(account=account, container=container, prefix=prefix, access_key=key,
                                  sas_token=sas, from_env=not (key or sas), config=config or None)


def open_repository(url: str, create: bool = False):
    """The repository at `url`; None when there is none and `create` is False (never published)."""
    import icechunk

    st = storage(url)
    try:
        if icechunk.Repository.exists(st):
            return icechunk.Repository.open(st)
        if not create:
            return None
        try:
            return icechunk.Repository.create(st)
        except icechunk.IcechunkError:  # another writer created it first: theirs is ours too
            return icechunk.Repository.open(st)
    except icechunk.IcechunkError as e:
        raise CapsprepError(f"{url}: {location.describe(e)}") from None


def tip(url: str) -> str | None:
    """The snapshot `main` points at now (None: never published)."""
    repo = open_repository(url)
    return None if repo is None else repo.lookup_branch(BRANCH)


def pin(url: str, snapshot: str) -> str:
    return f"{url}{PIN}{snapshot}"


def unpin(where: str) -> tuple[str, str]:
    url, _, snapshot = str(where).partition(PIN)
    if not snapshot:
        raise ValueError(f"{where} names no snapshot")
    return url, snapshot


def published(url: str) -> str | None:
    """`main`'s snapshot pinned (None when never published): what a reader keeps reading."""
    repo = open_repository(url)
    if repo is None:
        return None
    snap = repo.lookup_branch(BRANCH)
    if len(list(itertools.islice(repo.ancestry(snapshot_id=snap), 2))) < 2:  # only the first, empty snapshot
        return None  # (two steps of the history, not all of it: a reader's cost stays flat as versions pile up)
    return pin(url, snap)


def open_pinned(where: str) -> zarr.Group:
    """The store's group, read-only, as it was at the pinned snapshot."""
    url, snapshot = unpin(where)
    repo = open_repository(url)
    if repo is None:
        raise FileNotFoundError(url)
    return zarr.open_group(repo.readonly_session(snapshot_id=snapshot).store, mode="r")


def put_objects(session, objects: dict[str, bytes]) -> None:
    """Each key's bytes into the session's store, as they are (metadata and whole shard files)."""
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    proto = default_buffer_prototype()

    async def put():
        await asyncio.gather(*(session.store.set(k, proto.buffer.from_bytes(v)) for k, v in objects.items()))

    sync(put())  # on zarr's own loop, as every zarr call on this store is (and inside a running loop too)


def published_attrs(url: str) -> dict | None:
    """The group attributes of `main`'s snapshot (None when never published): its store_id, inputs_hash, ..."""
    where = published(url)
    return None if where is None else dict(open_pinned(where).attrs)
