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
    """``torch.export`` and ``torch.onnx.export`` replaced: the trace is the program's class name, the conversion
    records the traces it was given, waits a little, writes a placeholder."""
    exported: list[str] = []

    def export(program: str, *args: object, **kwargs: object) -> _FakeOnnxProgram:
        exported.append(program)
        time.sleep(0.25)  # several heartbeats
        return _FakeOnnxProgram()

    monkeypatch.setattr(formats, "trace", lambda program, inputs: type(program).__name__)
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
        "tracing the network with torch.export",
        "converting the network to ONNX",
        f"writing {output}",
    ):
        assert phase in text, text
    assert "... still running: converting the network to ONNX" in text  # the heartbeat while the exporter runs
    order = [text.index(phase) for phase in ("loading", "preparing", "tracing", "converting", "writing")]
    assert order == sorted(order), text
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
    assert "converting the map encoder to ONNX" in captured.err and "converting the streaming step" in captured.err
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


def test_one_trace_serves_every_format(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fake_onnx: list[str]) -> None:
    """An :class:`ExportTraces` passed to several exports traces each program once; another network's is refused."""
    from gamdtp.network import GAMDTP

    traced: list[str] = []

    def trace(program: torch.nn.Module, inputs: object) -> str:
        traced.append(type(program).__name__)
        return type(program).__name__

    monkeypatch.setattr(formats, "trace", trace)
    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", lambda _, package_path: Path(package_path).touch())
    network = GAMDTP(**TINY)
    traces = formats.ExportTraces(network)
    formats.export_network(network, "onnx", tmp_path / "m.onnx", traces=traces)
    formats.export_network(network, "pt2", tmp_path / "m.pt2", traces=traces)
    assert traced == ["GAMDTPProgram"] and fake_onnx == ["GAMDTPProgram"] and "network" in traces
    formats.export_network(network, "onnx", tmp_path / "s.onnx", streaming=True, traces=traces)
    assert traced == ["GAMDTPProgram", "MapProgram", "StreamingProgram"]
    with pytest.raises(ValueError, match="another network"):
        formats.export_network(GAMDTP(**TINY), "onnx", tmp_path / "x.onnx", traces=traces)
