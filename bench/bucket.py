"""The loader from an S3 endpoint against the same split on disk, with the round trip a bucket adds.

moto's S3 server runs on 127.0.0.1, in its own process, behind a small TCP relay that holds each request
for `latency` before passing it on (a cloud bucket answers in 10-50 ms; moto here in well under 1 ms). The split is
written to the bucket by the stages themselves (tracks, states, render). Then one epoch of the trainer's
stream (`ShardStream`, the order and samples of `capstrain fit`) is read from the folder and from the
bucket at several latencies and read-ahead depths; each line is its samples/s as a ratio to the folder's.
Before that, render writes the split again into each (`--overwrite`, twice in turns): the bucket's time (its
staging and its Icechunk commit) as a ratio to the folder's.

    python -m bench.bucket [--dataroot D] [--split train] [--latencies 0,20,50] [--depths 0,1,3]
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import click

from .record import emit

BIN = Path(sys.executable).parent


class Relay:
    """127.0.0.1:port -> target, each chunk from the client held `latency` seconds (one per request)."""

    def __init__(self, target: tuple[str, int], latency: float):
        self.target, self.latency = target, latency
        self.loop = asyncio.new_event_loop()
        ready = threading.Event()
        threading.Thread(target=self._serve, args=(ready,), daemon=True).start()
        ready.wait()

    def _serve(self, ready: threading.Event) -> None:
        asyncio.set_event_loop(self.loop)
        self.server = self.loop.run_until_complete(asyncio.start_server(self._relay, "127.0.0.1", 0))
        self.port = self.server.sockets[0].getsockname()[1]
        ready.set()
        self.loop.run_forever()

    async def _relay(self, reader, writer) -> None:
        up_r, up_w = await asyncio.open_connection(*self.target)

        async def pump(src, dst, delay: float):
            try:
                while data := await src.read(1 << 16):
                    if delay:
                        await asyncio.sleep(delay)
                    dst.write(data)
                    await dst.drain()
            except (ConnectionError, asyncio.CancelledError):
                pass
            finally:
                dst.close()

        await asyncio.gather(pump(reader, up_w, self.latency), pump(up_r, writer, 0.0))


def epoch_rate(out, split: str, prefetch: int) -> float:
    """Samples/s of one epoch of the trainer's stream of `split` (0 DataLoader workers)."""
    from capsprep.train.data.stream import ShardStream, load_split

    stream = ShardStream(load_split(out, split), buffer=512, prefetch=prefetch)
    t, n = time.perf_counter(), 0
    for _ in stream:
        n += 1
    return n / (time.perf_counter() - t)


def run(dataroot: Path, out: Path, split: str = "train", latencies=(0.0, 0.02, 0.05), depths=(0, 1, 3)) -> list:
    import socket

    from capsprep.pipeline.store import location

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        host, port = sock.getsockname()
    # its own process, as an endpoint is: in this one it would share the reader's interpreter lock
    server = subprocess.Popen([str(BIN / "moto_server"), "-H", host, "-p", str(port)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    for _ in range(100):
        with socket.socket() as sock:
            if sock.connect_ex((host, port)) == 0:
                break
        time.sleep(0.1)
    os.environ.update({"AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench", "AWS_DEFAULT_REGION":
                       "us-east-1", "AWS_ENDPOINT_URL": f"http://{host}:{port}"})
    location._filesystem.cache_clear()
    location.filesystem("s3://bench")[0].mkdir("bench")
    url = "s3://bench/out"
    for stage in ("tracks", "states", "render"):
        for s in dict.fromkeys(["train", split]):
            for where in (out, url):
                subprocess.run([str(BIN / "capsprep"), stage, "--split", s, "--dataroot", str(dataroot),
                                "--out", str(where)], check=True, stdout=subprocess.DEVNULL)
    # render again into both, timed in turns (the map caches are built by now): what writing to the bucket costs
    took = {"folder": [], "bucket": []}
    for _ in range(2):
        for where, key in ((out, "folder"), (url, "bucket")):
            t = time.perf_counter()
            subprocess.run([str(BIN / "capsprep"), "render", "--split", split, "--dataroot", str(dataroot), "--out",
                            str(where), "--overwrite"], check=True, stdout=subprocess.DEVNULL)
            took[key].append(time.perf_counter() - t)
    folder_s, bucket_s = min(took["folder"]), min(took["bucket"])
    disk = epoch_rate(out, split, 0)
    rows = [("folder", 0.0, 0, disk)]
    for latency in latencies:
        relay = Relay((host, port), latency)
        os.environ["AWS_ENDPOINT_URL"] = f"http://127.0.0.1:{relay.port}"
        location._filesystem.cache_clear()
        for depth in depths:
            rows.append(("bucket", latency, depth, epoch_rate(url, split, depth)))
    server.terminate()
    server.wait()
    emit(f"bucket render {split}, a fresh process, --overwrite (faster of 2): folder {folder_s:6.2f} s | bucket "
         f"{bucket_s:6.2f} s, {bucket_s / folder_s:.2f}x the folder's time")
    for where, latency, depth, rate in rows:
        what = "folder" if where == "folder" else f"bucket, +{latency * 1000:.0f} ms a request, {depth} shards ahead"
        emit(f"bucket epoch  {split}, the trainer's stream, {what:<38} {rate:7,.0f} samples/s | "
             f"against the folder {rate / disk:.2f}x")
    return rows


@click.command()
@click.option("--dataroot", type=click.Path(path_type=Path), default=Path("data/nuscenes-synth"), show_default=True)
@click.option("--out", type=click.Path(path_type=Path), default=Path("data/bench-bucket"), show_default=True,
              help="The folder side (written by the stages if missing).")
@click.option("--split", default="train", show_default=True)
@click.option("--latencies", default="0,20,50", show_default=True, help="Milliseconds added to each request.")
@click.option("--depths", default="0,1,3", show_default=True, help="Shards read ahead per reader.")
def main(dataroot: Path, out: Path, split: str, latencies: str, depths: str) -> None:
    run(dataroot, out, split, tuple(float(x) / 1000 for x in latencies.split(",")),
        tuple(int(x) for x in depths.split(",")))


if __name__ == "__main__":
    main()
