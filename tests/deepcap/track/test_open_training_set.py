"""``deepcap.track.run.open_training_set``, the one opening of a training set and its subject
for ``studio track`` and ``studio train``: each wrong input is a ``ConfigError`` that names the
folder and the fix, through both commands alike."""

from __future__ import annotations

import shutil

import pytest

from deepcap.track.run import open_training_set
from rig.cli.main import main
from rig.errors import ConfigError
from tests.one_line import one_line_error


def test_the_sets_own_subject_by_default(train_dataset):
    reader, subject = open_training_set(train_dataset, None)
    assert subject == train_dataset / "subject"
    assert len(reader.frames) > 0


def test_a_missing_folder_and_a_recording_are_no_training_set(tmp_path):
    with pytest.raises(ConfigError, match="not a training set: the folder does not exist"):
        open_training_set(tmp_path / "nothing", None)
    (tmp_path / "session").mkdir()
    with pytest.raises(ConfigError, match=r"no dataset.yaml.*studio dataset .*session"):
        open_training_set(tmp_path / "session", None)


def test_a_subject_folder_needs_its_subject_yaml(train_dataset, tmp_path):
    empty = tmp_path / "subject"
    empty.mkdir()
    with pytest.raises(ConfigError, match=r"subject folder .*subject not found .*--subject"):
        open_training_set(train_dataset, empty)
    copy = tmp_path / "copy"
    shutil.copytree(train_dataset / "subject", copy)
    assert open_training_set(train_dataset, copy)[1] == copy


@pytest.mark.parametrize("command", ["track", "train"])
def test_both_commands_say_it_in_one_line(command, train_dataset, tmp_path, capsys):
    code = main([command, str(train_dataset), "-o", str(tmp_path / "out"), "--device", "cpu",
                 "--subject", str(tmp_path / "none")])
    one_line_error(capsys, code, "subject folder", "--subject")
    code = main([command, str(tmp_path / "nothing"), "-o", str(tmp_path / "out"), "--device",
                 "cpu"])
    one_line_error(capsys, code, "not a training set")
