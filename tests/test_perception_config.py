"""Configs: flags generated from the dataclasses, --config replay, typed validation, the
documented command lines, the public API."""

from __future__ import annotations

import importlib
import json
import shlex
import subprocess
import sys
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Literal

import pytest

import perception
from perception.backbones import fit_model_config
from perception.checkpoint import SHIPPED_CHECKPOINT, read_checkpoint
from perception.cli import _parsers, main, train_config
from perception.config import STAGE1, EncoderSpec, SurgLATConfig, TrainConfig
from perception.errors import ConfigFileError, InvalidConfig, WeightsNotFound
from perception.flags import add_config_flags, apply_flags, config_flags
from perception.schema import Config, doc

REPO = Path(__file__).resolve().parents[1]
CNN = ["--data", "d", "--out", "o", "--encoder", "cnn"]


def _leaves(config: object, path: tuple[str, ...] = ()):
    for f in fields(config):
        value = getattr(config, f.name)
        if is_dataclass(value):
            yield from _leaves(value, (*path, f.name))
        else:
            yield (*path, f.name), f, value


def _at(config: object, path: tuple[str, ...]) -> object:
    for key in path:
        config = getattr(config, key)
    return config


def test_flag_defaults_are_the_dataclass_defaults():
    cfg = train_config(CNN)
    defaults = TrainConfig(data_root="d", out_dir="o", encoder=EncoderSpec(kind="cnn"))
    # only the model's geometry differs: it is taken from the encoder (512 / 2**3, D = 64)
    assert cfg == replace(defaults, model=replace(defaults.model, grid=64, embed_dim=64))
    plain = TrainConfig(data_root="d", out_dir="o")
    for flag in config_flags(TrainConfig):
        for path in flag.paths:
            if path not in (("data_root",), ("out_dir",)):
                assert flag.default == _at(plain, path), flag.names


def test_help_text_and_defaults_come_from_the_fields(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    defaults = TrainConfig(data_root="d", out_dir="o")
    checked = 0
    for path, f, value in _leaves(defaults):
        if not f.metadata["cli"] or path in (("data_root",), ("out_dir",)):
            continue
        shown = ("on" if value else "off") if isinstance(value, bool) else str(value)
        if value == "":
            shown = "''"
        assert f"{f.metadata['help']} (default: {shown})" in text, path
        checked += 1
    assert checked == len([f for f in config_flags(TrainConfig) if len(f.paths) == 1]) - 2


def test_generated_flags_follow_any_config_dataclass():
    @dataclass(frozen=True)
    class Demo(Config):
        count: int = field(default=3, metadata=doc("how many"))
        mode: Literal["a", "b"] = field(default="a", metadata=doc("which"))
        loud: bool = field(default=True, metadata=doc("shout", flag="shout"))
        fixed: float = field(default=0.5, metadata=doc("not a flag", cli=False))

    import argparse

    parser = argparse.ArgumentParser()
    flags = add_config_flags(parser, Demo)
    assert [f.names for f in flags] == [("--count",), ("--mode",), ("--shout",)]
    assert Demo.from_dict(apply_flags({}, parser.parse_args([]), flags)) == Demo()
    args = parser.parse_args(["--count", "7", "--mode", "b", "--no-shout"])
    assert Demo.from_dict(apply_flags({}, args, flags)) == Demo(count=7, mode="b", loud=False)
    with pytest.raises(SystemExit):
        parser.parse_args(["--mode", "c"])
    with pytest.raises(SystemExit):
        parser.parse_args(["--count", "x"])


def test_config_file_replays_and_flags_override(tmp_path):
    small = ["--input-size", "32", "--cnn-depth", "2", "--hidden-dim", "16", "--num-heads", "2"]
    original = train_config(
        [*CNN, *small, "--clip-len", "8", "--no-prior", "--lr2", "3e-4", "--w-temp", "0.5"]
    )
    path = tmp_path / "run.json"
    path.write_text(json.dumps(original.to_dict()))
    assert train_config(["--config", str(path)]) == original
    flags = ["--out", "elsewhere", "--lr1", "0.5", "--prior", "--batch-size", "3"]
    overridden = train_config(
        ["--config", str(path), *flags, "--stage2-batch-size", "5", "--input-size", "64"]
    )
    assert overridden == replace(
        original,
        out_dir="elsewhere",
        model=replace(original.model, use_prior=True, input_size=64, grid=16),
        encoder=replace(original.encoder, input_size=64),
        stage1=replace(original.stage1, lr=0.5, batch_size=3),
        stage2=replace(original.stage2, batch_size=5),
    )


def test_partial_config_file_takes_the_rest_from_the_defaults(tmp_path):
    path = tmp_path / "partial.json"
    path.write_text(
        json.dumps(
            {"data_root": "d", "out_dir": "o", "encoder": {"kind": "cnn"}, "stage1": {"epochs": 2}}
        )
    )
    cfg = train_config(["--config", str(path)])
    assert cfg.stage1 == replace(STAGE1, epochs=2)
    assert cfg == train_config([*CNN, "--stage1-epochs", "2"])


def test_ablation_flag_is_the_config_classmethod():
    cfg = train_config([*CNN, "--ablation", "no-prior-no-memory", "--hidden-dim", "64"])
    assert cfg.model == SurgLATConfig.no_prior_no_memory(
        **{**cfg.model.to_dict(), "use_prior": True}
    )
    assert not (cfg.model.use_prior or cfg.model.recurrent_state)


def test_missing_required_flags_are_named(capsys):
    with pytest.raises(SystemExit) as info:
        train_config(["--encoder", "cnn"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--data" in err and "--out" in err


def test_bad_config_files_raise_typed_errors(tmp_path, capsys):
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{not json")
    with pytest.raises(ConfigFileError, match="not JSON"):
        train_config(["--config", str(bad_json)])
    with pytest.raises(ConfigFileError, match="cannot be read"):
        train_config(["--config", str(tmp_path / "none.json")])
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"data_root": "d", "out_dir": "o", "stage1": {"lr": "fast"}}))
    with pytest.raises(InvalidConfig) as info:
        train_config(["--config", str(wrong)])
    assert info.value.field == "stage1.lr" and info.value.value == "fast"
    wrong.write_text(json.dumps({"data_root": "d", "out_dir": "o", "stage3": {}}))
    assert main(["train", "--config", str(wrong)]) == 2
    assert "stage3" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("data", "where"),
    [
        ({"model": {"hidden_dim": 16.5}}, "model.hidden_dim"),
        ({"model": {"use_prior": 1}}, "model.use_prior"),
        ({"model": {"center_decoding": "mean"}}, "model.center_decoding"),
        ({"encoder": "cnn"}, "encoder"),
        ({"seed": -1}, "seed"),
    ],
)
def test_from_dict_names_the_bad_field(data, where):
    with pytest.raises(InvalidConfig) as info:
        TrainConfig.from_dict({"data_root": "d", "out_dir": "o", **data})
    assert info.value.field == where


def test_encoder_spec_validation_names_the_field():
    with pytest.raises(InvalidConfig) as info:
        EncoderSpec(kind="vit")
    assert (info.value.field, info.value.value) == ("encoder.kind", "vit")
    with pytest.raises(InvalidConfig) as info:
        EncoderSpec(kind="cnn", depth=0)
    assert (info.value.field, info.value.value) == ("encoder.depth", 0)
    with pytest.raises(InvalidConfig) as info:
        fit_model_config(SurgLATConfig(), EncoderSpec(kind="cnn", input_size=60, depth=3))
    assert (info.value.field, info.value.value) == ("input_size", 60)
    with pytest.raises(WeightsNotFound, match="dinov3-dir"):
        fit_model_config(SurgLATConfig(), EncoderSpec(kind="dinov3"))


def _documented_commands(subcommand: str) -> list[list[str]]:
    """The arguments after `-m perception` of every `SUBCOMMAND` command line in the code
    blocks of docs/perception.md (continued lines joined)."""
    lines, inside = [], False
    for line in (REPO / "docs" / "perception.md").read_text().splitlines():
        if line.startswith("```"):
            inside = not inside
        elif inside and lines and lines[-1].endswith("\\"):
            lines[-1] = lines[-1][:-1] + " " + line
        elif inside:
            lines.append(line)
    out = []
    for line in lines:
        if f"-m perception {subcommand} " in line:
            words = shlex.split(line, comments=True)
            out.append(words[words.index("perception") + 1 :])
    return out


def test_documented_command_lines_parse():
    parser = _parsers().main
    for sub in ("generate", "train", "evaluate"):
        commands = _documented_commands(sub)
        assert commands, sub
        for argv in commands:
            if argv[-1] == "...":  # "... and so on" in the docs
                argv = argv[:-1]
            parser.parse_args(argv)


def test_documented_shipped_command_gives_the_shipped_config():
    shipped = read_checkpoint(SHIPPED_CHECKPOINT).train
    runs = [argv for argv in _documented_commands("train") if "--encoder" in argv]
    cnn = next(argv for argv in runs if argv[argv.index("--encoder") + 1] == "cnn")
    assert train_config(cnn[1:]) == shipped


def test_documented_paper_command_gives_the_paper_config(tmp_path):
    from transformers import DINOv3ViTConfig

    DINOv3ViTConfig(patch_size=16, hidden_size=768).save_pretrained(tmp_path)
    runs = _documented_commands("train")
    paper = next(argv for argv in runs if "dinov3" in argv)
    argv = [str(tmp_path) if a.startswith("/weights/") else a for a in paper[1:]]
    cfg = train_config(argv)
    assert cfg.model == SurgLATConfig()  # 512 / 16 = 32 x 32 tokens of width 768
    assert cfg.encoder == EncoderSpec(weights_dir=str(tmp_path))


def test_generate_flags_come_from_synthetic_config(tmp_path):
    out = tmp_path / "synth"
    argv = ["generate", "--out", str(out), "--train-videos", "1", "--val-videos", "0"]
    assert (
        main([*argv, "--width", "40", "--height", "32", "--frames-min", "3", "--frames-max", "3"])
        == 0
    )
    frames = sorted((out / "images" / "train").rglob("*.jpg"))
    assert len(frames) == 3
    import cv2

    assert cv2.imread(str(frames[0])).shape == (32, 40, 3)


def test_public_api_imports_from_perception():
    from perception import (  # noqa: F401  (the names the package promises)
        AttentionTargetPipeline,
        CNNEncoder,
        DINOv3Encoder,
        EncoderSpec,
        LossWeights,
        StageConfig,
        SurgLATConfig,
        SurgLATTracker,
        Target,
        TrainConfig,
        load_model,
    )

    assert set(perception.__all__) == set(perception._MODULE_OF)
    for name in perception.__all__:
        module = importlib.import_module(perception._MODULE_OF[name])
        assert getattr(perception, name) is getattr(module, name), name
    assert perception.SurgLATTracker is importlib.import_module("perception.tracker").SurgLATTracker
    with pytest.raises(AttributeError, match="no_such_name"):
        perception.no_such_name  # noqa: B018


def test_import_perception_loads_no_torch():
    code = "import sys, perception, perception.config; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert out.stdout.strip() == "False", out.stderr
