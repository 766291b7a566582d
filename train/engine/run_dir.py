"""--run-dir on an object store: the run lives in a local mirror, and each file goes to the bucket whole.

A run writes many small things the way a folder allows (atomic renames, appends to metrics.jsonl, a
lock) and reads them back (--resume, eval). An object store takes whole objects only, so the engine
keeps its folder and this shell moves files: `pull` copies the run's objects into a mirror under
CAPSPREP_CACHE, `push` puts each file changed since as one object (visible whole or not at all),
checkpoints last and last.pt the very last, in the order the engine writes them. A run killed between
two puts leaves last.pt one epoch behind on the bucket, which --resume redoes, as it does in a folder.

A plain folder passes through untouched: `local` is the folder itself and push does nothing.

A command that writes the run (`fit`) takes the run's lock on the mirror before it pulls, so a second one on
the same URL stops at the lock, and the pull clears everything of the mirror but the lock. A command that only
reads it, or adds a file beside a running fit (`eval`, `summary`), pulls into a folder of its own, so that it
never deletes a running fit's mirror with its unpushed epoch. Every object's key is joined under the mirror
by `paths.join_under`: a key with '..' in it is refused before anything is fetched.
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.paths import env_int, join_under
from capsprep.pipeline.store import layout, location
from capsprep.pipeline.store.atomic import private_dir
from capsprep.pipeline.store.lock import output_lock

LAST = ("best.pt", "last.pt")  # put after everything else, in this order (last.pt is what --resume reads)


@dataclass
class RunDir:
    where: Path | str  # the --run-dir as given: a folder, or an object store's URL
    local: Path  # where the engine reads and writes
    _seen: dict = field(default_factory=dict)  # file -> (size, mtime) as last pulled or pushed

    @property
    def remote(self) -> bool:
        return location.is_remote(self.where)

    def pull(self) -> None:
        """The mirror made the bucket's copy of the run (empty when the run is new); its lock folder stays."""
        if not self.remote:
            return
        location.check_reachable(str(self.where))
        fs, path = location.filesystem(str(self.where))
        try:
            keys = fs.find(path, detail=False)
        except FileNotFoundError:
            keys = []
        # every destination checked before anything is deleted or fetched
        dsts = [(key, join_under(self.local, key[len(path):].lstrip("/"), f"object {key} of {self.where}"))
                for key in keys if key[len(path):].strip("/")]
        self.local.mkdir(parents=True, exist_ok=True)
        for child in self.local.iterdir():  # ours: made under the cache by an earlier pull
            if child != layout.locks(self.local):
                shutil.rmtree(child) if child.is_dir() and not child.is_symlink() else child.unlink()
        for key, dst in dsts:
            dst.parent.mkdir(parents=True, exist_ok=True)
            fs.get_file(key, str(dst))
        self._seen = self._state()

    def push(self) -> None:
        """Each file changed since the last pull or push, as one object; checkpoints last."""
        if not self.remote:
            return
        now = self._state()
        changed = sorted((f for f, st in now.items() if self._seen.get(f) != st), key=_order)
        fs, path = location.filesystem(str(self.where))
        for name in changed:
            fs.put_file(str(self.local / name), f"{path}/{name}")
            self._seen[name] = now[name]

    def _state(self) -> dict[str, tuple[int, int]]:
        """The run's files (a lock or a temporary, named with a leading dot, is no part of it)."""
        out = {}
        for f in self.local.rglob("*"):
            rel = f.relative_to(self.local)
            if f.is_file() and not any(p.startswith(".") for p in rel.parts):
                st = f.stat()
                out[rel.as_posix()] = (st.st_size, st.st_mtime_ns)
        return out


def _order(name: str) -> tuple[int, str]:
    return (LAST.index(name) + 1 if name in LAST else 0, name)


def mirror(where) -> Path:
    """Where a bucket's run is mirrored on this host (one per URL and, under torchrun, per rank: ranks on one host
    must not pull over each other)."""
    rank = env_int("RANK", 0)
    return layout.local_cache(where, f"run-rank{rank}" if rank else "run")


def run_dir(where) -> RunDir:
    return RunDir(where, mirror(where) if location.is_remote(where) else Path(where))


@contextlib.contextmanager
def synced(where, push: bool = True, lock: str | None = None) -> Iterator[RunDir]:
    """The run dir, pulled first; what was written is pushed at the end, whether the command ended well or not
    (a failed fit's nonfinite_batch.json is worth having). `lock`: the run's lock taken first (a writer's: on
    the mirror, before its pull); without one, a bucket's run is pulled into a folder of this command's own."""
    rd = run_dir(where)
    with contextlib.ExitStack() as stack:
        if lock is not None:
            stack.enter_context(output_lock(rd.local, lock))
        elif rd.remote:
            rd.local.parent.mkdir(parents=True, exist_ok=True)
            rd.local = private_dir(rd.local.parent, f".{rd.local.name}.read-")
            stack.callback(shutil.rmtree, rd.local, True)
        rd.pull()
        try:
            yield rd
        except BaseException:
            if push:
                with contextlib.suppress(Exception):  # the first error is the one to tell
                    rd.push()
            raise
        if push:
            try:
                rd.push()
            except Exception as e:  # the bucket went away at the end
                raise CapsprepError(f"{where}: the run's files could not be put there ({location.describe(e)}); "
                                    f"they are in {rd.local}") from None
