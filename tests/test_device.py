"""The GPU by default: every command that runs a model asks for CUDA when it is there (`--device auto`), or for
what `--device` says; an unusable choice is one line; the run says where it ran.

No GPU is needed: CUDA is reported available (torch.accelerator stays off, so Adam asks for no device) and every
`.to(...)` is logged and carried out on the CPU, as a machine with a GPU would be asked."""

from __future__ import annotations

import json

import pytest
import torch

from capsprep.train.engine import device as devices
from tests import cli


@pytest.fixture
def fake_cuda(monkeypatch):
    """CUDA reported available with two GPUs; returns the devices every Tensor.to / Module.to asked for."""
    asked: list[tuple[str, str]] = []
    tensor_to, module_to = torch.Tensor.to, torch.nn.Module.to

    def record(kind, args, kwargs):
        dev = kwargs.pop("device", None)
        rest = []
        for a in args:
            if isinstance(a, (str, torch.device)):
                dev = a
            else:
                rest.append(a)
        if dev is not None:
            asked.append((kind, str(torch.device(dev))))
        return rest, kwargs

    def fake_tensor_to(self, *args, **kwargs):
        rest, kwargs = record("tensor", list(args), dict(kwargs))
        return tensor_to(self, *rest, **kwargs) if rest or kwargs.get("dtype") is not None else self

    def fake_module_to(self, *args, **kwargs):
        rest, kwargs = record("module", list(args), dict(kwargs))
        kwargs.pop("non_blocking", None)
        return module_to(self, *rest, **kwargs) if rest or kwargs else self

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.accelerator, "is_available", lambda: False)  # else Adam asks the driver for a stream
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda *a: "Test GPU")
    monkeypatch.setattr(torch.Tensor, "to", fake_tensor_to)
    monkeypatch.setattr(torch.nn.Module, "to", fake_module_to)
    monkeypatch.setattr(torch.Tensor, "pin_memory", lambda self, *a, **k: self)
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", torch.backends.cudnn.benchmark)  # restored after
    monkeypatch.setattr(devices, "GPU_WORKERS", 0)  # the batches come from this process: its patches hold
    return asked


@pytest.fixture(scope="module")
def small(tiny_root, tmp_path_factory):
    """The 3-scene dataroot's stores: train_val (82 samples) to train on, train (2) to select on, val (80) to
    score: the whole fit / eval / predict path in seconds."""
    out = tmp_path_factory.mktemp("device-out")
    for stage in ("tracks", "states", "render"):
        for split in ("train", "train_val", "val"):
            assert cli.capsprep(stage, "--split", split, "--dataroot", tiny_root, "--out", out).returncode == 0
    assert cli.capsprep("baselines", "--split", "val", "--dataroot", tiny_root, "--out", out).returncode == 0
    return out


def _fit(out, run, *extra):
    return cli.capstrain("fit", "--out", out, "--run-dir", run, "--epochs", "1", "--batch-size", "16",
                         "--max-train-samples", "32", "--train-split", "train_val", "--val-split", "train", *extra)


def test_fit_eval_and_predict_ask_every_tensor_and_module_onto_the_gpu_when_there_is_one(small, tmp_path, fake_cuda):
    run = tmp_path / "run"
    r = _fit(small, run)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[0].startswith("fit on cuda:0 (Test GPU)")  # the first line names the device
    assert json.loads((run / "config.json").read_text())["runtime"]["device"] == "cuda:0"
    fit_asked = list(fake_cuda)
    assert {d for _, d in fit_asked} == {"cuda:0"}  # nothing asked for another device
    assert ("module", "cuda:0") in fit_asked and sum(k == "tensor" for k, _ in fit_asked) > 3  # model and batches
    assert torch.backends.cudnn.benchmark
    fake_cuda.clear()
    for cmd in ("eval", "predict"):
        r = cli.capstrain(cmd, "--out", small, "--run-dir", run)
        assert r.returncode == 0, r.stderr
    assert {d for _, d in fake_cuda} == {"cuda:0"} and ("module", "cuda:0") in fake_cuda
    results = json.loads((run / "results.json").read_text())
    assert results["capsule"]["device"] == "cuda:0" and "device" not in results["physics_oracle"]


def test_device_cpu_overrides_the_gpu_and_cuda_n_is_that_gpu(fake_cuda):
    from capsprep.train.engine.distributed import from_env

    assert from_env("cpu").device == "cpu" and from_env("auto").device == "cuda:0"
    assert from_env("cuda:1").device == "cuda:1" and from_env("cuda").device == "cuda:0"


@pytest.mark.slow  # a fit and an eval through the CLI; the choice itself is tested just above
def test_device_cpu_overrides_the_gpu_and_cuda_n_chooses_one(small, tmp_path, fake_cuda):
    run = tmp_path / "run"
    assert _fit(small, run, "--device", "cpu").returncode == 0
    assert fake_cuda and {d for _, d in fake_cuda} == {"cpu"}
    assert json.loads((run / "config.json").read_text())["runtime"]["device"] == "cpu"
    fake_cuda.clear()
    r = cli.capstrain("eval", "--out", small, "--run-dir", run, "--device", "cuda:1")
    assert r.returncode == 0, r.stderr
    assert {d for _, d in fake_cuda} == {"cuda:1"}


@pytest.mark.parametrize("choice, says", [("cuda:7", "GPU 7 does not exist here (2 visible"),
                                          ("tpu", "expected auto, cpu, cuda or cuda:N")])
def test_a_device_that_is_not_there_is_one_line_before_any_file(small, tmp_path, fake_cuda, choice, says):
    r = _fit(small, tmp_path / "run", "--device", choice)
    assert r.returncode != 0 and says in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "run").exists()


def test_cuda_without_a_gpu_is_refused_in_one_line_and_auto_is_the_cpu(small, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    r = _fit(small, tmp_path / "run", "--device", "cuda")
    assert r.returncode != 0 and "no CUDA GPU is usable here" in r.stderr and len(r.stderr.splitlines()) == 1
    assert str(devices.resolve("auto")) == "cpu" and devices.default_workers(torch.device("cpu")) == 0
    r = _fit(small, tmp_path / "run", "--precision", "fp16")
    assert r.returncode != 0 and "fp16 needs a GPU" in r.stderr


@pytest.mark.slow  # CPU autocast to bf16 is slow: 10 s for one tiny epoch
def test_bf16_autocasts_the_step_and_still_trains(small, tmp_path):
    run = tmp_path / "run"
    r = _fit(small, run, "--device", "cpu", "--precision", "bf16")
    assert r.returncode == 0, r.stderr
    line = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
    assert line["train_loss"] > 0 and json.loads((run / "config.json").read_text())["runtime"]["precision"] == "bf16"


def test_a_checkpoint_written_on_a_gpu_loads_on_a_machine_without_one(tmp_path, monkeypatch):
    from capsprep.train.engine import checkpoint

    seen = []
    load = torch.load
    monkeypatch.setattr(torch, "load", lambda *a, **k: seen.append(k.get("map_location")) or load(*a, **k))
    checkpoint.save(tmp_path / "x.pt", {"model": {"w": torch.ones(2)}, "config": {}})
    assert checkpoint.load(tmp_path / "x.pt")["model"]["w"].device.type == "cpu" and seen == ["cpu"]


def test_a_batch_pins_and_moves_every_field():
    from capsprep import Batch

    b = Batch(rows=torch.arange(2), states=torch.zeros(2, 5, 5), target=None)
    moved = b.to("cpu", non_blocking=True)
    assert moved.target is None and torch.equal(moved.states, b.states)
    assert hasattr(Batch, "pin_memory")  # DataLoader(pin_memory=True) calls it on a batch of this type


@pytest.mark.slow
def test_the_gpu_bench_runs_its_rows_and_says_which_bound_holds(stores, capsys):
    from bench import gpu

    assert gpu.run(stores, "auto") == [] and "skipped: no GPU" in capsys.readouterr().out  # none here
    rows = gpu.run(stores, "cpu", samples=32, steps=1, precisions=("32",))  # on the CPU: the bench itself works
    assert [r["model"] for r in rows] == [m for m, _ in gpu.MODELS]
    assert all(r["fit"] > 0 and r["compute"] > 0 and r["loader"] > 0 for r in rows)
    said = [line for line in capsys.readouterr().out.splitlines() if "fit/compute" in line]
    assert len(said) == 2 and all(("waits on the loader" in x) != ("the GPU bounds it" in x) for x in said)
