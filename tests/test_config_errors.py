"""A user's mistake in a config, the data root or a checkpoint gives one clear error line.

Every case runs the ``gamdtp`` command (``python -m gamdtp``, or :func:`gamdtp.cli.main` in this
process where that is enough) and checks that stderr holds exactly one ``gamdtp <command>: error:``
line naming the problem and what to fix, that no traceback is printed and that the exit status is 2.
"""

from __future__ import annotations

from pathlib import Path

import forked
import pytest

from gamdtp.cli import main

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ["--config", str(ROOT / "configs" / "av2.yaml"), "--config", str(ROOT / "configs" / "cpu_tiny.yaml")]


def _error_lines(stderr: str, command: str) -> list[str]:
    assert "Traceback" not in stderr, stderr
    return [line for line in stderr.splitlines() if line.startswith(f"gamdtp {command}: error:")]


def _single_error(stderr: str, command: str) -> str:
    lines = _error_lines(stderr, command)
    assert len(lines) == 1, stderr
    return lines[0]


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _run_main(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    status = main(argv)
    return status, capsys.readouterr().err


def test_yaml_syntax_error_names_the_file_and_the_line(tmp_path: Path) -> None:
    config = _write(tmp_path / "broken.yaml", "trainer:\n  max_epochs: 3\n  callbacks: [a, b\nmodel: {}\n")
    result = forked.run(["fit", *CONFIGS, "--config", str(config)], tmp_path / "fit.log", cwd=tmp_path)
    assert result.returncode == 2
    line = _single_error(result.stderr, "fit")
    assert str(config) in line and "invalid YAML" in line and "line 3" in line and "fix the syntax" in line


def test_missing_config_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, err = _run_main(["validate", "--config", str(tmp_path / "nowhere.yaml")], capsys)
    assert status == 2
    line = _single_error(err, "validate")
    assert f"config file {tmp_path / 'nowhere.yaml'} does not exist" in line


def test_unknown_key_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = _write(tmp_path / "typo.yaml", "trainer:\n  max_epoch: 3\n")
    status, err = _run_main(["fit", *CONFIGS, "--config", str(config)], capsys)
    assert status == 2
    line = _single_error(err, "fit")
    assert "unknown option 'trainer.max_epoch'" in line and "check the spelling" in line


def test_unknown_model_argument_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = _write(tmp_path / "typo.yaml", "model:\n  init_args:\n    hiden_dim: 8\n")
    status, err = _run_main(["fit", *CONFIGS, "--config", str(config)], capsys)
    assert status == 2
    line = _single_error(err, "fit")
    assert "hiden_dim" in line


@pytest.mark.parametrize(
    ("text", "key", "value"),
    [
        ("trainer:\n  max_epochs: lots\n", "trainer.max_epochs", "lots"),
        ("data:\n  train_batch_size: two\n", "data.train_batch_size", "two"),
    ],
)
def test_wrong_type_names_key_value_and_expected_type(
    text: str, key: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = _write(tmp_path / "types.yaml", text)
    status, err = _run_main(["fit", *CONFIGS, "--config", str(config)], capsys)
    assert status == 2
    line = _single_error(err, "fit")
    assert key in line and repr(value) in line and "int" in line


def test_wrong_type_on_the_command_line(capsys: pytest.CaptureFixture[str]) -> None:
    status, err = _run_main(["fit", *CONFIGS, "--trainer.max_epochs", "lots"], capsys)
    assert status == 2
    assert "trainer.max_epochs" in _single_error(err, "fit")


@pytest.mark.slow
def test_wrong_data_root_says_what_to_set(tmp_path: Path) -> None:
    root = tmp_path / "no_such_dataset"
    result = forked.run(
        [
            "fit", *CONFIGS,
            "--data.root", str(root), "--data.cache_dir", str(tmp_path / "cache"),
            "--trainer.default_root_dir", str(tmp_path / "run"),
        ],
        tmp_path / "fit.log", cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 2
    line = _single_error(result.stderr, "fit")
    assert f"data.root {root} does not exist" in line and "set data.root" in line


def test_missing_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "epoch=3.ckpt"
    for command in ("fit", "validate", "test", "predict"):
        status, err = _run_main([command, *CONFIGS, "--ckpt_path", str(missing)], capsys)
        assert status == 2
        line = _single_error(err, command)
        assert f"checkpoint {missing} does not exist" in line and "--ckpt_path last" in line


def test_preprocess_wrong_root_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, err = _run_main(
        ["preprocess", "--dataset", "av2", "--root", str(tmp_path / "nowhere"), "--split", "train", "--quiet"], capsys
    )
    assert status == 2
    assert "Traceback" not in err
    assert len([line for line in err.splitlines() if "error" in line]) == 1, err
    assert str(tmp_path / "nowhere") in err


def test_debug_variable_shows_the_traceback(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GAMDTP_DEBUG", "1")
    with pytest.raises(Exception, match="does not exist"):
        main(["validate", "--config", str(tmp_path / "nowhere.yaml")])


def test_help_still_works(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--help"])
    assert exit_info.value.code == 0
    assert "--ckpt_path" in capsys.readouterr().out
