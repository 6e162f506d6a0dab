"""Two-stage training: loss decreases, resume continues, DDP with 2 gloo processes, CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from perception.checkpoint import load_model, read_checkpoint
from perception.config import STAGE1, STAGE2, EncoderSpec, LossWeights, SurgLATConfig, TrainConfig
from perception.data.arrays import load_split
from perception.data.synthetic import SyntheticConfig, write_split
from perception.losses import surglat_loss
from perception.train import train

REPO = Path(__file__).resolve().parents[1]
MODEL = SurgLATConfig(
    input_size=32,
    grid=8,
    embed_dim=16,
    hidden_dim=16,
    num_heads=2,
    num_evidence_tokens=4,
    num_state_tokens=2,
    short_cache=4,
    long_cache=8,
    num_prototypes=2,
    heatmap_size=8,
)
ENCODER = EncoderSpec(kind="cnn", input_size=32, embed_dim=16, depth=2, width=8)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    cfg = SyntheticConfig(width=48, height=40, frames_min=20, frames_max=24)
    write_split(root, "train", 3, seed=3, cfg=cfg)
    return root


def _cfg(data, out, **stage1) -> TrainConfig:
    return TrainConfig(
        data_root=str(data),
        out_dir=str(out),
        model=MODEL,
        encoder=ENCODER,
        stage1=replace(STAGE1, seq_len=8, lr=3e-3, batch_size=2, warmup_steps=0, **stage1),
        stage2=replace(
            STAGE2, epochs=1, seq_len=8, lr=1e-3, batch_size=2, warmup_steps=0, max_steps=3
        ),
        num_threads=1,
        checkpoint_every=2,
        device="cpu",  # auto would train on a GPU where there is one
    )


def _clip_loss(model, data) -> float:
    videos, _ = load_split(data, "train", 32)
    v = videos[0]
    x = torch.from_numpy(v.images[:16]).permute(0, 3, 1, 2).float().div(255).unsqueeze(0)
    with torch.no_grad():
        out, _ = model.eval()(x)
    c = torch.from_numpy(v.centers[:16]).float().unsqueeze(0)
    s = torch.from_numpy(v.sizes[:16]).float().unsqueeze(0)
    return float(surglat_loss(out, c, s, torch.ones(1, 16, dtype=torch.bool), LossWeights()).total)


def test_training_reduces_loss_and_writes_artifacts(data, tmp_path):
    cfg = _cfg(data, tmp_path / "run", epochs=6, max_steps=30)
    path = train(cfg)
    assert path == tmp_path / "run" / "model.pt"
    assert (tmp_path / "run" / "last.pt").is_file()
    log = (tmp_path / "run" / "train.log").read_text()
    assert "stage 2 epoch 0" in log and "done in" in log
    trained = load_model(path)
    torch.manual_seed(cfg.seed)
    from perception.backbones import build_encoder
    from perception.model import SurgLAT

    initial = SurgLAT(build_encoder(ENCODER), MODEL)  # same seed -> the run's initial weights
    assert _clip_loss(trained, data) < 0.8 * _clip_loss(initial, data)
    meta = read_checkpoint(path).metadata
    assert meta["global_steps"] == 33 and meta["videos"] == 3 and meta["train_time_s"] > 0


def test_resume_continues_from_last_checkpoint(data, tmp_path):
    out = tmp_path / "run"
    train(_cfg(data, out, epochs=1, max_steps=4))
    first = read_checkpoint(out / "model.pt").metadata["global_steps"]
    assert first == 4 + 3
    # a longer stage 1 resumed from last.pt (which recorded the end of both stages)
    resumed = train(_cfg(data, out, epochs=1, max_steps=4), resume=True)
    assert read_checkpoint(resumed).metadata["global_steps"] == first
    assert "resumed at" in (out / "train.log").read_text()


def test_resume_without_checkpoint_names_the_file(data, tmp_path):
    from perception.errors import WeightsNotFound

    with pytest.raises(WeightsNotFound, match="last.pt"):
        train(_cfg(data, tmp_path / "empty", epochs=1, max_steps=1), resume=True)


def _env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1")
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_ddp_two_gloo_processes(data, tmp_path):
    out = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--standalone",
        "-m",
        "perception",
        "train",
        "--data",
        str(data),
        "--out",
        str(out),
        "--encoder",
        "cnn",
        "--input-size",
        "32",
        "--cnn-depth",
        "2",
        "--cnn-width",
        "8",
        "--cnn-embed-dim",
        "16",
        "--hidden-dim",
        "16",
        "--num-heads",
        "2",
        "--heatmap-size",
        "8",
        "--clip-len",
        "8",
        "--seg-len",
        "8",
        "--batch-size",
        "1",
        "--stage1-epochs",
        "1",
        "--stage2-epochs",
        "1",
        "--stage1-max-steps",
        "3",
        "--stage2-max-steps",
        "2",
        "--threads",
        "1",
        "--device",
        "cpu",  # two gloo ranks, also on a machine with fewer GPUs than ranks
    ]
    proc = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=240, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    log = (out / "train.log").read_text()
    assert "world size 2" in log
    meta = read_checkpoint(out / "model.pt").metadata
    assert meta["world_size"] == 2 and meta["global_steps"] == 5
    assert np.isfinite(_clip_loss(load_model(out / "model.pt"), data))


def test_cli_frozen_dinov3_with_cached_tokens(data, tmp_path):
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    weights = tmp_path / "dino"
    DINOv3ViTModel(
        DINOv3ViTConfig(
            hidden_size=16,
            intermediate_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            patch_size=8,
            num_register_tokens=2,
        )
    ).save_pretrained(weights)
    out = tmp_path / "dino_run"
    from perception.cli import main

    rc = main(
        [
            "train",
            "--data",
            str(data),
            "--out",
            str(out),
            "--encoder",
            "dinov3",
            "--dinov3-dir",
            str(weights),
            "--input-size",
            "32",
            "--hidden-dim",
            "16",
            "--num-heads",
            "2",
            "--heatmap-size",
            "8",
            "--clip-len",
            "8",
            "--seg-len",
            "8",
            "--batch-size",
            "2",
            "--stage1-epochs",
            "1",
            "--stage2-epochs",
            "1",
            "--stage1-max-steps",
            "2",
            "--stage2-max-steps",
            "2",
            "--threads",
            "1",
            "--device",
            "cpu",
        ]
    )
    assert rc == 0
    payload = read_checkpoint(out / "model.pt")
    assert not any(k.startswith("encoder.") for k in payload.state_dict)  # frozen: not stored
    assert "cached tokens True" in (out / "train.log").read_text()
    model = load_model(out / "model.pt")
    assert model.encoder.frozen and model.config.grid == 4


def test_cli_reports_missing_dinov3_dir(data, tmp_path, capsys):
    from perception.cli import main

    rc = main(
        [
            "train",
            "--data",
            str(data),
            "--out",
            str(tmp_path / "x"),
            "--dinov3-dir",
            str(tmp_path / "missing"),
        ]
    )
    assert rc == 2
    assert "missing" in capsys.readouterr().err


def test_config_round_trip_in_log(data, tmp_path):
    cfg = _cfg(data, tmp_path / "r", epochs=1, max_steps=1)
    train(cfg)
    line = next(
        ln for ln in (tmp_path / "r" / "train.log").read_text().splitlines() if " config " in ln
    )
    logged = json.loads(line.split(" config ", 1)[1])
    assert SurgLATConfig.from_dict(logged["model"]) == MODEL


def test_run_writes_a_config_that_replays(data, tmp_path):
    from perception.cli import train_config

    cfg = _cfg(data, tmp_path / "r", epochs=1, max_steps=1)
    train(cfg)
    written = tmp_path / "r" / "config.json"
    assert TrainConfig.from_dict(json.loads(written.read_text())) == cfg
    assert train_config(["--config", str(written)]) == cfg
    assert train_config(["--config", str(written), "--seed", "5"]) == replace(cfg, seed=5)


def test_resume_refuses_a_different_config_naming_the_field(data, tmp_path):
    from perception.errors import ConfigMismatch

    cfg = _cfg(data, tmp_path / "run", epochs=1, max_steps=2)
    train(cfg)
    changed = replace(cfg, stage1=replace(cfg.stage1, lr=1e-2))
    with pytest.raises(ConfigMismatch) as info:
        train(changed, resume=True)
    assert (info.value.field, info.value.stored, info.value.given) == ("stage1.lr", 3e-3, 1e-2)
    assert "stage1.lr" in str(info.value) and "0.003" in str(info.value)
    with pytest.raises(ConfigMismatch, match="model.use_prior"):
        train(replace(cfg, model=replace(MODEL, use_prior=False)), resume=True)
    # fields that change nothing that is trained may differ
    train(replace(cfg, num_threads=2, checkpoint_every=7), resume=True)


def test_cli_resume_restores_the_stored_config(data, tmp_path, capsys):
    from perception.cli import main, train_config

    out = tmp_path / "run"
    cfg = _cfg(data, out, epochs=1, max_steps=2)
    train(cfg)
    assert train_config(["--out", str(out), "--resume"]) == cfg
    assert main(["train", "--out", str(out), "--resume", "--lr2", "0.5"]) == 2
    err = capsys.readouterr().err
    assert "stage2.lr" in err and "0.001" in err and "0.5" in err
    assert main(["train", "--out", str(out), "--resume"]) == 0  # nothing left to train


def test_resume_file_and_model_share_one_format(data, tmp_path):
    out = tmp_path / "run"
    cfg = _cfg(data, out, epochs=1, max_steps=2)
    train(cfg)
    last, final = read_checkpoint(out / "last.pt"), read_checkpoint(out / "model.pt")
    assert last.train == final.train == cfg and last.model == final.model == MODEL
    assert final.resume is None  # the optimiser state only in the resume file
    assert set(last.resume) == {"optimizer", "progress"} and last.resume["optimizer"]["state"]
    assert last.metadata["global_steps"] == final.metadata["global_steps"] == 2 + 3
    for k, v in final.state_dict.items():
        torch.testing.assert_close(last.state_dict[k], v)
    assert np.isfinite(_clip_loss(load_model(out / "last.pt"), data))


def test_fine_tuning_starts_from_the_checkpoint_and_its_run(data, tmp_path):
    from perception.cli import train_config
    from perception.errors import InvalidConfig
    from perception.train import build_model

    cfg = _cfg(data, tmp_path / "base", epochs=1, max_steps=2)
    base = train(cfg)
    # the CLI takes the checkpoint's run as the base; data and run directory must be given
    tuned = train_config(
        ["--init-from", str(base), "--data", str(data), "--out", str(tmp_path / "ft")]
    )
    assert tuned.model == MODEL and tuned.encoder == ENCODER and tuned.stage1 == cfg.stage1
    assert tuned.init_from == str(base) and tuned.out_dir == str(tmp_path / "ft")
    with pytest.raises(SystemExit):
        train_config(["--init-from", str(base), "--out", str(tmp_path / "ft")])  # no --data
    # the weights before the first step are the checkpoint's, not a fresh initialisation
    start = build_model(tuned).state_dict()
    for k, v in load_model(base).state_dict().items():
        torch.testing.assert_close(start[k], v)
    path = train(replace(tuned, stage1=replace(tuned.stage1, max_steps=1)))
    assert read_checkpoint(path).train.init_from == str(base)
    # another architecture is refused, naming the field
    with pytest.raises(InvalidConfig, match=r"model.hidden_dim is 16 there, 32 here"):
        build_model(replace(tuned, model=replace(MODEL, hidden_dim=32)))


def test_streamed_split_trains_to_the_same_weights_as_the_split_in_memory(data, tmp_path):
    from perception.data.arrays import stream_split

    # the streamed split reads the same letterboxed frames and targets as the one in memory
    held, _ = load_split(data, "train", 32)
    for n_threads in (1, 3):  # decoded one by one or side by side: the same
        streamed = stream_split(data, "train", 32, threads=n_threads)
        assert [v.name for v in streamed] == [v.name for v in held]
        for s, m in zip(streamed, held, strict=True):
            assert len(s) == len(m)
            np.testing.assert_array_equal(s.images[np.arange(len(s))], m.images)
            np.testing.assert_array_equal(s.images[2:5], m.images[2:5])
            np.testing.assert_array_equal(s.images[[4, 1, 4]], m.images[[4, 1, 4]])
            for name in ("centers", "sizes", "valid", "boxes_px", "frame_indices"):
                np.testing.assert_array_equal(getattr(s, name), getattr(m, name))
    # so a run reading its batches from disk ends with the same weights, bit for bit, though
    # it gathers the next batch in a background thread while a step runs
    import threading

    from perception import train as train_module

    threads: list[str] = []
    gather = train_module._Data.gather

    def recording(self, items):
        threads.append(threading.current_thread().name)
        return gather(self, items)

    cfg = _cfg(data, tmp_path / "mem", epochs=1, max_steps=3)
    train_module._Data.gather = recording
    try:
        a = read_checkpoint(train(cfg))  # in memory: every gather in the training loop
        assert threads and set(threads) == {"MainThread"}
        threads.clear()
        b = read_checkpoint(train(replace(cfg, out_dir=str(tmp_path / "disk"), stream=True)))
    finally:
        train_module._Data.gather = gather
    # all but each stage's first batch (gathered before any step runs) in the fetcher's thread
    assert sum(t.startswith("gather") for t in threads) == len(threads) - 2
    assert a.state_dict.keys() == b.state_dict.keys()
    for k, v in a.state_dict.items():
        assert torch.equal(v, b.state_dict[k]), k
    assert "streamed from disk" in (tmp_path / "disk" / "train.log").read_text()
    # with --loader-threads 3 each clip's frames are decoded in a pool: the same weights
    from perception.data import arrays

    decoders: list[str] = []
    decode = arrays.StreamedFrames._decode

    def recording_decode(self, t):
        decoders.append(threading.current_thread().name)
        return decode(self, t)

    arrays.StreamedFrames._decode = recording_decode
    try:
        pooled = replace(cfg, out_dir=str(tmp_path / "pool"), stream=True, loader_threads=3)
        c = read_checkpoint(train(pooled))
    finally:
        arrays.StreamedFrames._decode = decode
    assert decoders and all(t.startswith("ThreadPoolExecutor") for t in decoders)
    for k, v in a.state_dict.items():
        assert torch.equal(v, c.state_dict[k]), k
    # a resume keeps the setting: with a frame that cannot be decoded the two differ in length
    from perception.errors import ConfigMismatch, InvalidConfig

    with pytest.raises(ConfigMismatch, match="stream"):
        train(replace(cfg, stream=True), resume=True)
    # the number of decoding threads changes nothing that is trained: free on resume
    train(replace(pooled, loader_threads=2), resume=True)
    for bad in (0, -1, True, 1.5, "2"):
        with pytest.raises(InvalidConfig, match="loader_threads"):
            replace(cfg, loader_threads=bad)


def test_streamed_frame_that_cannot_be_decoded_is_black_and_unlabelled(data, tmp_path):
    import shutil
    import warnings

    from perception.data.arrays import stream_split
    from perception.data.surgatt import CorruptedFrameWarning

    root = tmp_path / "copy"
    shutil.copytree(data, root)
    video = sorted((root / "images" / "train").iterdir())[0]
    frames = sorted(video.iterdir())
    frames[3].write_bytes(b"not a jpeg")
    for n_threads in (1, 4):  # (warned and dropped in the caller's thread, in frame order)
        (v,) = [
            s for s in stream_split(root, "train", 32, threads=n_threads) if s.name == video.name
        ]
        assert v.valid[3]  # labelled until the frame is read
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            imgs = v.images[np.arange(2, 6)]
            again = v.images[np.arange(3, 4)]  # warned once per frame
        assert [w.category for w in caught] == [CorruptedFrameWarning]
        assert str(frames[3].name) in str(caught[0].message)
        assert not imgs[1].any() and not again.any() and imgs[0].any() and imgs[2].any()
        # its targets become an unlabelled frame's (as load_split gives one), the others stay
        assert not v.valid[3] and v.valid[2] and v.valid[4]
        assert np.isnan(v.boxes_px[3]).all() and not np.isnan(v.boxes_px[2]).any()
        assert v.centers[3].tolist() == [0.5, 0.5] and v.sizes[3].tolist() == [0.25, 0.25]


def test_device_is_resolved_or_refused_naming_the_value(monkeypatch):
    from perception.errors import InvalidConfig
    from perception.train import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    for spec in ("cuda", "cuda:1"):
        with pytest.raises(InvalidConfig, match=rf"device.*'{spec}'.*is_available\(\) is False"):
            resolve_device(spec)
    # with two CUDA devices: auto and cuda follow torchrun's LOCAL_RANK, cuda:N is N
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert resolve_device("auto") == torch.device("cuda", 1)
    assert resolve_device("cuda") == torch.device("cuda", 1)
    assert resolve_device("cuda:0") == torch.device("cuda", 0)
    with pytest.raises(InvalidConfig, match=r"cuda:2.*2 CUDA devices"):
        resolve_device("cuda:2")
    monkeypatch.setenv("LOCAL_RANK", "x")
    with pytest.raises(InvalidConfig, match=r"LOCAL_RANK.*'x'"):
        resolve_device("cuda")
    # under torchrun every rank takes its own GPU: a fixed cuda:N, or no LOCAL_RANK, is refused
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert resolve_device("cuda", world=2) == torch.device("cuda", 1)
    with pytest.raises(InvalidConfig, match=r"cuda:0.*each of the 2 ranks"):
        resolve_device("cuda:0", world=2)
    monkeypatch.delenv("LOCAL_RANK")
    assert resolve_device("cuda") == torch.device("cuda", 0)  # a single process
    with pytest.raises(InvalidConfig, match=r"LOCAL_RANK"):
        resolve_device("auto", world=2)
    for bad in ("gpu", "cuda:", "cuda:-1", "CPU", 0):
        with pytest.raises(InvalidConfig, match=r"device.*auto, cpu, cuda or cuda:N"):
            replace(_cfg("d", "o"), device=bad)


def test_a_run_that_cannot_start_leaves_no_run_directory(data, tmp_path):
    from perception.errors import DatasetError

    out = tmp_path / "new" / "nested" / "run"  # its parents are made too, and taken back
    with pytest.raises(DatasetError, match="no split 'nope'"):
        train(replace(_cfg(data, out, epochs=1, max_steps=1), split="nope"))
    assert not (tmp_path / "new").exists()
    # clips longer than every video: refused before config.json or a log line is written
    long_clips = _cfg(data, out, epochs=1, max_steps=1)
    long_clips = replace(long_clips, stage1=replace(long_clips.stage1, seq_len=64))
    with pytest.raises(DatasetError, match="no video has 64 frames"):
        train(long_clips)
    assert not (tmp_path / "new").exists()
    # a directory that was there before stays as it was: no empty train.log is added
    out.mkdir(parents=True)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError):
        train(replace(_cfg(data, out, epochs=1, max_steps=1), split="nope"))
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert (out / "notes.txt").read_text() == "mine"


def test_decode_benchmark_times_each_thread_count(capsys):
    """`python -m perception.bench --decode`: a clip through StreamedFrames per setting."""
    from perception.bench import main as bench_main

    assert bench_main(["--decode", "--decode-threads", "2", "--decode-rounds", "1"]) == 0
    out = capsys.readouterr().out
    assert "loader threads 1:" in out and "loader threads 2:" in out and "frames/s" in out
    assert bench_main(["--decode", "--decode-threads", "0"]) == 2
    assert "--decode-threads" in capsys.readouterr().err
