"""``gamdtp export`` from the user's side: phases printed while it runs, and every written path in full.

The exporters are replaced by stand-ins that write a placeholder file (the real exports are checked in
tests/test_export.py and tests/test_export_streaming.py); what is tested here is what the command says.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import torch

from gamdtp.cli import main
from gamdtp.export import cli as export_cli
from gamdtp.export import formats
from gamdtp.model import GAMDTPModule
from tests.test_network import TINY

pytest.importorskip("onnx")
pytest.importorskip("onnxscript")


def _checkpoint(tmp_path: Path) -> Path:
    module = GAMDTPModule(dataset="interaction", **TINY)
    path = tmp_path / "tiny.ckpt"
    torch.save(
        {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams), "pytorch-lightning_version": "2"},
        path,
    )
    return path


class _FakeOnnxProgram:
    def save(self, path: str) -> None:
        Path(path).write_bytes(b"onnx")


@pytest.fixture
def fake_onnx(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """``torch.onnx.export`` replaced: it records the programs it was given, waits a little, writes a placeholder."""
    exported: list[str] = []

    def export(program: torch.nn.Module, *args: object, **kwargs: object) -> _FakeOnnxProgram:
        exported.append(type(program).__name__)
        time.sleep(0.25)  # several heartbeats
        return _FakeOnnxProgram()

    monkeypatch.setattr(torch.onnx, "export", export)
    monkeypatch.setattr(export_cli, "HEARTBEAT_SECONDS", 0.05)
    return exported


def test_export_prints_its_phases_and_the_full_paths(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], fake_onnx: list[str]
) -> None:
    output = tmp_path / "deploy" / "gamdtp.onnx"
    assert main(["export", "--ckpt_path", str(_checkpoint(tmp_path)), "--format", "onnx", "--output", str(output)]) == 0
    captured = capsys.readouterr()
    assert fake_onnx == ["GAMDTPProgram"]
    phases = captured.err.splitlines()
    assert all(line.startswith("gamdtp export [") and " s] " in line for line in phases), phases
    text = captured.err
    for phase in (
        "loading",
        "preparing the example inputs",
        "tracing the network with torch.export and converting it to ONNX",
        f"writing {output}",
    ):
        assert phase in text, text
    assert "... still running: tracing the network" in text  # the heartbeat while the exporter runs
    assert text.index("loading") < text.index("preparing") < text.index("tracing") < text.index("writing")
    (result,) = captured.out.splitlines()
    assert result.startswith(f"gamdtp export: wrote {output} and {output}.json in ")
    assert f"gamdtp.export.formats.ExportedGAMDTP('{output}')" in result
    assert output.is_file() and Path(f"{output}.json").is_file()


@pytest.mark.slow
def test_streaming_export_names_all_three_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], fake_onnx: list[str]
) -> None:
    output = tmp_path / "deploy" / "step.onnx"
    argv = ["export", "--ckpt_path", str(_checkpoint(tmp_path)), "--format", "onnx", "--output", str(output)]
    assert main([*argv, "--streaming"]) == 0
    captured = capsys.readouterr()
    assert fake_onnx == ["MapProgram", "StreamingProgram"]
    assert "converting it to ONNX" in captured.err and "the map encoder" in captured.err
    map_file = output.with_name("step.map.onnx")
    assert captured.out.startswith(f"gamdtp export: wrote {output}, {map_file} and {output}.json in ")
    assert "ExportedStreaming(" in captured.out


def test_pt2_export_says_it_compiles(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    lines: list[str] = []
    monkeypatch.setattr(formats, "trace", lambda program, inputs: "traced")
    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", lambda _, package_path: Path(package_path).touch())
    from gamdtp.network import GAMDTP

    path = formats.export_network(GAMDTP(**TINY), "pt2", tmp_path / "m.pt2", progress=lines.append)
    assert path.is_file() and lines[-2:] == [
        "tracing the network with torch.export (every size dynamic)",
        f"compiling the network with AOTInductor (a C++ compilation: the longest step) -> {path}",
    ]
