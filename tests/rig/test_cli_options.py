"""``rig.cli.options``: the options several commands share, and their conversions. A bad value is
one ``error:`` line and exit code 2 through every command that takes the option."""

from __future__ import annotations

import pytest
import typer

from rig.cli.main import main, run_app
from rig.cli.options import (
    Device,
    Threads,
    camera_names,
    frame_range,
    resolve_device,
    set_torch_threads,
)
from rig.errors import ConfigError
from tests.one_line import one_line_error


@pytest.mark.parametrize("text, want", [
    (None, (None, None)), ("", (None, None)), ("3:9", (3, 9)), ("3:", (3, None)),
    (":9", (None, 9)), (":", (None, None)), ("5", (5, None)), ("-2:4", (-2, 4)),
])
def test_frame_range(text, want):
    assert frame_range(text) == want


@pytest.mark.parametrize("text", ["a:b", "1:2:3", "x", "1.5:"])
def test_a_bad_frame_range_names_the_option(text):
    with pytest.raises(ConfigError, match=r"--frames must look like FIRST:STOP"):
        frame_range(text)


@pytest.mark.parametrize("text, want", [
    (None, None), ("", None), ("cam_a", ["cam_a"]), ("cam_a, cam_b,", ["cam_a", "cam_b"]),
    (" , ", []),
])
def test_camera_names(text, want):
    assert camera_names(text) == want


def test_auto_device_follows_cuda(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == "cpu"
    assert resolve_device("cpu") == "cpu"
    with pytest.raises(ConfigError, match="--device cuda: no CUDA device"):
        resolve_device("cuda:1")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == "cuda"
    assert resolve_device("cuda:1") == "cuda:1"


def test_threads_zero_keeps_torchs_default():
    import torch

    before = torch.get_num_threads()
    try:
        set_torch_threads(0)
        assert torch.get_num_threads() == before
        set_torch_threads(1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_a_shared_option_parses_in_a_command(monkeypatch, capsys):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    seen = {}

    def cmd(device: Device = "auto", threads: Threads = 0) -> None:
        seen["device"], seen["threads"] = resolve_device(device), threads

    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(cmd)
    assert run_app(app, ["--threads", "3"]) == 0
    assert seen == {"device": "cpu", "threads": 3}
    assert one_line_error(capsys, run_app(app, ["--device", "cuda"]), "--device cuda")


@pytest.mark.parametrize("command", ["train", "track", "infer", "finetune"])
def test_every_device_command_turns_a_missing_cuda_into_one_line(command, monkeypatch, tmp_path,
                                                                  capsys):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    inputs = [str(tmp_path / "in")] if command in ("train", "track") else [
        str(tmp_path / "model"), str(tmp_path / "video")]
    code = main([command, *inputs, "-o", str(tmp_path / "out"), "--device", "cuda"])
    one_line_error(capsys, code, "--device cuda")


@pytest.mark.parametrize("command", ["infer", "finetune", "track"])
def test_every_frames_command_rejects_a_bad_range_in_one_line(command, tmp_path, capsys):
    inputs = [str(tmp_path / "in")] if command == "track" else [
        str(tmp_path / "model"), str(tmp_path / "video")]
    code = main([command, *inputs, "-o", str(tmp_path / "out"), "--device", "cpu",
                 "--frames", "a:b"])
    one_line_error(capsys, code, "--frames")


def test_the_command_list_gives_each_command_one_paragraph(capsys):
    """``studio --help`` lists every command with the first paragraph of its help as one
    line of text (the docstring's own line breaks collapsed), wrapped by the terminal only."""
    from rig.cli.main import build_app, short_help

    assert short_help("Build the set: per camera\n    and frame.\n\n    More.") == (
        "Build the set: per camera and frame.")
    assert short_help(None) is None and short_help("  ") is None
    app = build_app()
    commands = [c for c in app.registered_commands] + [g for g in app.registered_groups]
    assert len(commands) >= 10
    for c in commands:
        assert c.short_help and "\n" not in c.short_help, c.name
