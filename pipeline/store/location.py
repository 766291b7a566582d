"""Where OUT is: a local folder, or a prefix on an object store (s3://, az://, gs://: an fsspec URL).

fsspec's filesystems do all the talking (s3fs, adlfs, gcsfs): credentials and the endpoint come the way each
library takes them (AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID, a profile; AZURE_STORAGE_CONNECTION_STRING;
GOOGLE_APPLICATION_CREDENTIALS), so MinIO, Ceph or any S3-compatible store works with no flag of ours, and
no credential is ever in our arguments, outputs or logs. What the object side cannot do (rename, flock) a
sharded store gets from its Icechunk repository's commits instead (`repository.py`, `commit.py`).
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

from capsprep.pipeline.errors import CapsprepError

LOCAL = ("", "file", "local")
S3, AZURE, GCS = ("s3", "s3a"), ("az", "abfs", "abfss"), ("gs", "gcs")  # the object stores' URL schemes


def scheme(out) -> str:
    text = str(out)
    return text.split("://", 1)[0].lower() if "://" in text else ""


def is_remote(out) -> bool:
    return scheme(out) not in LOCAL


def local_path(out) -> Path:
    """A local OUT as a Path (file://… and plain paths)."""
    text = str(out)
    return Path(text.split("://", 1)[1]) if "://" in text else Path(text)


def join(out, *parts: str) -> str:
    """A key under a remote OUT: 's3://b/p' + 'render', 'x' -> 's3://b/p/render/x'."""
    return "/".join([str(out).rstrip("/"), *(p.strip("/") for p in parts)])


def join_read(out, name: str, what: str) -> str:
    """A key under a remote OUT for a `name` read from the bucket itself (a staging run's prefix, an index's
    name): a plain relative name, or one line (`paths.plain_name`)."""
    from capsprep.pipeline.paths import plain_name

    return join(out, *plain_name(name, what, out))


@functools.cache
def _filesystem(proto: str):
    import fsspec

    try:
        # listings cached by s3fs would hide another writer's objects: this code never lists to decide
        # what exists, but a cache of "absent" after a write would still lie.
        return fsspec.filesystem(proto, use_listings_cache=False, skip_instance_cache=True)
    except (ImportError, ValueError) as e:
        raise CapsprepError(f"{proto}:// needs its fsspec filesystem ({e})") from None


# A forked worker must not use its parent's filesystem (fsspec's asynchronous ones refuse: not fork-safe): each
# process makes its own.
os.register_at_fork(after_in_child=_filesystem.cache_clear)


def filesystem(url: str):
    """(fsspec filesystem, path inside it) of a remote URL."""
    proto = scheme(url)
    return _filesystem(proto), str(url).split("://", 1)[1]


def zarr_store(url: str, read_only: bool):
    """A zarr store of a remote URL. zarr makes its own asynchronous filesystem, on its own event loop (one made
    for fsspec's loop fails there), except on Azure: an asynchronous adlfs instance closes its client in a
    finalizer with no loop to run on, a traceback at every exit (fsspec/adlfs#495). There zarr gets this module's
    synchronous filesystem, its calls run in zarr's threads (fsspec's wrapper), and the finalizer on fsspec's
    loop, which lives until the process ends."""
    from zarr.storage import FsspecStore

    if scheme(url) in AZURE:
        from fsspec.implementations.asyn_wrapper import AsyncFileSystemWrapper

        fs, path = filesystem(url)
        return FsspecStore(AsyncFileSystemWrapper(fs, asynchronous=True), path=path, read_only=read_only)
    return FsspecStore.from_url(url, read_only=read_only, storage_options={"use_listings_cache": False})


def check_reachable(url: str) -> None:
    """One line when the bucket cannot be used: the endpoint down, credentials missing or refused, the bucket
    missing. Called before a stage starts, so that the failure comes before any work."""
    fs, path = filesystem(url)
    bucket = path.split("/", 1)[0]
    try:
        fs.ls(bucket, detail=False, refresh=True)  # one request that needs the bucket and the right to read it
    except FileNotFoundError:
        raise CapsprepError(f"{url}: the bucket {bucket!r} does not exist (create it first: no stage creates "
                            f"a bucket)") from None
    except PermissionError as e:
        raise CapsprepError(f"{url}: access denied ({_first_line(e)}): check the credentials in the "
                            f"environment or profile") from None
    except Exception as e:  # botocore's NoCredentialsError, aiohttp's connection errors, ...
        raise CapsprepError(f"{url}: {describe(e)}") from None


def describe(e: BaseException) -> str:
    """An object store's failure in words, without a traceback and without a secret."""
    name, text = type(e).__name__, _first_line(e)
    if "Credential" in name or "credentials" in text.lower():
        return "no credentials found (set AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY or a profile)"
    if "InvalidAccessKeyId" in text or "SignatureDoesNotMatch" in text or "Forbidden" in text:
        return "the credentials were refused (InvalidAccessKeyId / SignatureDoesNotMatch)"
    if "failed to authenticate" in text or "AuthenticationFailed" in text or "ClientAuthentication" in name:
        return "the credentials were refused (Azure: AuthenticationFailed): check the account key or SAS token"
    if "Connect" in name or "connect" in text.lower() or "Endpoint" in name:
        return f"the endpoint does not answer ({text[:100]})"
    return f"{name}: {text[:120]}"


def _first_line(e: BaseException) -> str:
    return (str(e).splitlines() or [""])[0]


def is_file(path) -> bool:
    if is_remote(path):
        fs, key = filesystem(str(path))
        return fs.isfile(key)
    return Path(path).is_file()


def read_bytes(path) -> bytes:
    if is_remote(path):
        fs, key = filesystem(str(path))
        return fs.cat_file(key)
    return Path(path).read_bytes()


def read_text(path) -> str:
    return read_bytes(path).decode()


def with_suffix(path, suffix: str):
    """`path` with its suffix replaced (a Path's with_suffix, for a URL too)."""
    if not is_remote(path):
        return Path(path).with_suffix(suffix)
    head, name = str(path).rsplit("/", 1)
    return f"{head}/{name.rsplit('.', 1)[0] if '.' in name else name}{suffix}"


def put_bytes(path, data: bytes) -> None:
    """One object PUT on an object store (atomic per object); locally, the atomic write's rename."""
    if is_remote(path):
        fs, key = filesystem(str(path))
        fs.pipe_file(key, data)
        return
    from capsprep.pipeline.store.atomic import write_bytes

    write_bytes(Path(path), data)


def save_figure(fig, path, dpi: int = 90) -> None:
    """A matplotlib figure as a PNG, whole or not at all (put_bytes), to a file or an object; then closed."""
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    plt.close(fig)
    put_bytes(path, buf.getvalue())


# Web servers hold files, not a store: nothing can be listed, locked or written there, and a run dir or an OUT
# always is. Refused in one line wherever a path or a URL is taken, rather than failing deep in fsspec.
NOT_STORES = ("http", "https", "ftp")


def as_out(value):
    """A command line's OUT: a Path for a folder (file:// included), the URL itself for an object store."""
    if value is None or isinstance(value, Path):
        return value
    if scheme(value) in NOT_STORES:
        raise CapsprepError(f"{value}: a {scheme(value)}:// URL is a web server's file, not a store capsprep can "
                            f"list and write: copy it to a folder, or use an object store (s3://)")
    return str(value).rstrip("/") if is_remote(value) else local_path(value)


def click_type():
    """--out's click type: a folder or a URL (click.Path would fold s3://b/p into s3:/b/p)."""
    import click

    class Out(click.ParamType):
        name = "PATH|URL"

        def convert(self, value, param, ctx):
            try:
                return as_out(value)
            except CapsprepError as e:
                self.fail(str(e), param, ctx)

    return Out()


def folder_type():
    """A local path's click type that refuses a URL (click.Path would fold s3://b/p into the folder s3:/b/p)."""
    import click

    class Local(click.ParamType):
        name = "PATH"

        def convert(self, value, param, ctx):
            if isinstance(value, str) and is_remote(value):
                self.fail(f"{value} is an object store's URL; this option takes a local path (a URL goes to --out, "
                          f"--run-dir or --trajectory-set)", param, ctx)
            return local_path(value) if value is not None else None

    return Local()
