"""``gamdtp preprocess``: summary, resume / up to date, errors naming the file, counted skips."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from synthetic_av2 import write_av2_scenario

from datamodules import cache
from datamodules.preprocess import main
from gamdtp.cli import main as gamdtp_main


@pytest.fixture()
def av2_root(tmp_path: Path) -> Path:
    root = tmp_path / "av2"
    for seed in range(3):
        write_av2_scenario(root / "train", seed=seed, num_other_agents=1)
    write_av2_scenario(root / "val", split="val", seed=7, num_other_agents=1)
    return root


def _args(root: Path, cache_dir: Path, *splits: str) -> list[str]:
    split_args = [item for split in splits for item in ("--split", split)]
    return ["--dataset", "av2", "--root", str(root), *split_args, "--cache-dir", str(cache_dir)]


def _manifest(cache_dir: Path, name: str) -> dict:
    return json.loads((cache_dir / name / cache.MANIFEST_NAME).read_text())


def test_converts_splits_and_prints_a_summary(
    av2_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cache_dir = tmp_path / "cache"
    args = _args(av2_root, cache_dir, "train", "val")
    assert gamdtp_main(["preprocess", *args, "--num-workers", "0", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "av2 train: 3 scenarios, 3 written, 0 already cached, 0 skipped" in out
    assert "av2 val: 1 scenarios, 1 written" in out and "scenarios/s" in out
    assert _manifest(cache_dir, "av2_train")["keys"] == sorted(path.name for path in (av2_root / "train").iterdir())

    assert main([*args, "--quiet"]) == 0
    assert "av2 train: up to date, 3 scenarios (0 skipped)" in capsys.readouterr().out
    assert main([*args, "--quiet", "--force", "--num-workers", "0"]) == 0
    assert "rebuilt: rebuild requested" in capsys.readouterr().out
    write_av2_scenario(av2_root / "train", seed=11, num_other_agents=1)  # added after the build
    assert main([*args, "--quiet"]) == 0
    assert "av2 train: up to date, 3 scenarios" in capsys.readouterr().out
    assert main([*args, "--quiet", "--rescan", "--num-workers", "0"]) == 0
    assert "av2 train: 4 scenarios, 1 written, 3 already cached" in capsys.readouterr().out


def test_resumes_after_an_interruption(av2_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cache_dir = tmp_path / "cache"
    args = [*_args(av2_root, cache_dir, "train"), "--quiet"]
    assert main([*args, "--num-workers", "0"]) == 0
    folder = cache_dir / "av2_train"
    (folder / cache.MANIFEST_NAME).unlink()  # as if the run had been killed before its end
    victim = sorted(folder.glob(f"*{cache.SUFFIX}"))[0]
    victim.unlink()
    (folder / f".{victim.name}.123.abcd{cache.TMP_SUFFIX}").write_bytes(b"half")
    capsys.readouterr()
    assert main([*args, "--num-workers", "0"]) == 0
    assert "3 scenarios, 1 written, 2 already cached" in capsys.readouterr().out
    assert victim.is_file() and not list(folder.glob(f".*{cache.TMP_SUFFIX}"))


@pytest.mark.slow
def test_an_unreadable_scenario_is_named_or_counted(
    av2_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    broken = sorted((av2_root / "train").iterdir())[1]
    parquet = next(broken.glob("*.parquet"))
    parquet.write_bytes(b"not a parquet file")
    args = [*_args(av2_root, tmp_path / "c", "train"), "--quiet"]
    assert main([*args, "--num-workers", "0"]) == 1
    err = capsys.readouterr().err
    assert str(parquet) in err and "--on-error skip" in err
    assert main([*args, "--num-workers", "2", "--on-error", "skip"]) == 0
    out = capsys.readouterr().out
    assert "3 scenarios, 1 written, 1 already cached, 1 skipped" in out and f"(e.g. {parquet})" in out
    manifest = _manifest(tmp_path / "c", "av2_train")
    assert [entry["key"] for entry in manifest["skipped"]] == [broken.name] and len(manifest["keys"]) == 2


def test_wrong_root_and_wrong_options_say_what_to_fix(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--dataset", "av2", "--root", str(tmp_path / "nowhere"), "--split", "train"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0] and "check the dataset root and the split name" in err[0]
    with pytest.raises(SystemExit) as caught:
        main(["--dataset", "av2", "--root", str(tmp_path), "--split", "train", "--window-stride", "5"])
    assert caught.value.code == 2 and "--window-stride applies to interaction only" in capsys.readouterr().err


def test_a_case_selection_builds_the_cache_the_data_module_reads(tmp_path: Path) -> None:
    """``--files`` / ``--case-range`` pre-build exactly the cache folder of a ``data.parts`` selection."""
    from synthetic_interaction import SyntheticTrack, write_case_csv, write_lanelet2_osm

    from datamodules.datamodule import GAMDTPDataModule

    root = tmp_path / "interaction"
    write_lanelet2_osm(root / "maps" / "LOC.osm")
    track = [SyntheticTrack("1", "car", 1, 40, (1.0, 1.7), (4.0, 0.0))]
    write_case_csv(root / "train" / "LOC_train.csv", {case: track for case in range(1, 6)})
    write_case_csv(root / "train" / "OTHER_train.csv", {1: track})
    args = ["--dataset", "interaction", "--root", str(root), "--split", "train", "--cache-dir", str(tmp_path / "c")]
    assert main([*args, "--files", "LOC_train", "--case-range", "2", "4", "--num-workers", "0", "--quiet"]) == 0
    (folder,) = [p for p in (tmp_path / "c").iterdir() if p.is_dir()]
    assert sorted(p.stem for p in folder.glob("*.pt")) == [f"LOC_train-{case}" for case in (2, 3, 4)]
    module = GAMDTPDataModule(
        str(root), "interaction", train_split=None, val_split=None, test_split=None, cache_dir=str(tmp_path / "c"),
        num_historical_steps=10, num_future_steps=30, preprocess=False,
        parts={"val": [{"name": "loc", "split": "train", "options": {"files": ["LOC_train"], "case_range": [2, 4]}}]},
    )  # fmt: skip
    module.setup("validate")  # preprocess=False: only reads a ready cache
    assert len(module.datasets["val"]) == 3
