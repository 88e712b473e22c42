"""The comparison tables of the documentation are what ``benchmarks/compare.py`` prints from the kept runs
(``benchmarks/results``), and the kept runs say which code and settings produced them."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from benchmarks.compare import MARKER, docs_differences, docs_table, main

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "docs" / "results.md", ROOT / "README.md"]
NOT_GENERATED = "<!-- not generated: runs not kept -->"


@pytest.mark.parametrize("path", DOCS, ids=lambda path: path.name)
def test_docs_tables_are_what_compare_prints_from_the_kept_runs(path: Path) -> None:
    assert MARKER.search(path.read_text()), f"{path.name} has no <!-- compare: ... --> table"
    _, problems = docs_differences(path)
    assert not problems, "\n".join(problems) + "\nregenerate: python benchmarks/compare.py --update-docs " + str(path)


def test_one_changed_digit_in_a_docs_table_fails_and_update_docs_restores_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = DOCS[0].read_text()
    body = MARKER.search(text)
    assert body is not None
    digit = body.start("body") + re.search(r"\d\.\d{3}", body["body"]).start()  # type: ignore[union-attr]
    changed = text[:digit] + str((int(text[digit]) + 1) % 10) + text[digit + 1 :]
    copy = tmp_path / "results.md"
    copy.write_text(changed)
    _, problems = docs_differences(copy)
    assert len(problems) == 1 and f"{copy}:{text.count(chr(10), 0, body.start()) + 1}:" in problems[0]
    assert main(["--check-docs", str(copy)]) == 1
    assert main(["--update-docs", str(copy)]) == 0 and copy.read_text() == text
    assert main(["--check-docs", str(copy)]) == 0
    assert "every compare table is current" in capsys.readouterr().out


def test_every_comparison_table_is_generated_or_marked_as_not_kept() -> None:
    """A table with a seeds column is a comparison: between compare markers, or right after the marker
    that says its runs were not kept."""
    text = DOCS[0].read_text()
    generated = [(match.start(), match.end()) for match in MARKER.finditer(text)]
    for match in re.finditer(r"^\|[^\n]*\| seeds \|[^\n]*$", text, flags=re.M):
        inside = any(start < match.start() < end for start, end in generated)
        marked = text[: match.start()].rstrip().endswith(NOT_GENERATED)
        line = text.count("\n", 0, match.start()) + 1
        assert inside or marked, f"docs/results.md:{line}: a comparison table neither generated nor marked not kept"


def test_a_marker_with_no_kept_runs_or_a_bad_argument_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no finished run"):
        docs_table(f"benchmarks/plans/ep0.yaml --out {tmp_path}")
    with pytest.raises(ValueError, match="unrecognized arguments: --colums"):
        docs_table("benchmarks/plans/ep0.yaml --out benchmarks/results/ep0 --colums minJointFDE")


def test_every_kept_run_says_which_commit_and_config_produced_it() -> None:
    files = sorted((ROOT / "benchmarks" / "results").glob("*/*/seed*/result.json"))
    assert files
    for path in files:
        result = json.loads(path.read_text())
        name = path.relative_to(ROOT)
        assert re.fullmatch(r"[0-9a-f]{40}", result["commit"]["sha"]), name
        assert result["commit"]["at"] in ("trained", "recorded"), name
        assert result["config"]["model"]["init_args"], name
        assert set(result["provenance"]) >= {"commit", "hparams", "config"}, name
        if result["commit"]["at"] == "recorded":  # backfilled: nothing claimed as trained that was not kept
            assert result["hparams"] is None and result["provenance"]["config"].startswith("reconstructed"), name
        seed = int(path.parent.name.removeprefix("seed"))
        assert result["config"]["seed_everything"] == seed and f"--seed_everything {seed}" in result["command"], name


def test_the_development_section_names_the_ci_test_command_and_a_fast_loop() -> None:
    readme = (ROOT / "README.md").read_text()
    development = readme.split("## Development", 1)[1].split("\n## ", 1)[0]
    commands = [
        line.strip()
        for block in re.findall(r"```bash\n(.+?)\n```", development, flags=re.S)
        for line in block.splitlines()
    ]
    ci = next(line for line in (ROOT / ".ci" / "run").read_text().splitlines() if "python -m pytest" in line)
    assert ci[ci.index("python -m pytest") :].strip() in commands, "the Development section's full suite is not CI's"
    assert any('-m "not slow"' in command for command in commands), "no fast loop in the Development section"


def _pinned(args: list[object]) -> dict[tuple[str, ...], object]:
    """A plan variant's ``--model.init_args.X value`` / ``--data.X value`` arguments as config paths -> values."""
    import yaml

    from benchmarks.compare import variant_arguments

    pins = {}
    for key, value in variant_arguments(args):  # as the tables' labels read them: a flag takes no value
        path = tuple(key.split("."))
        if path[0] in ("model", "data") and value is not None:
            pins[path] = yaml.safe_load(value)
    return pins


def test_every_kept_run_was_trained_with_what_its_variant_pins() -> None:
    """A plan variant states the settings it differs in: every kept run of it has those values in its config (a
    recipe default changed after a run would otherwise relabel the run). Runs are kept under
    ``benchmarks/results/<plan>[_<suffix>]/<variant>/seedN``."""
    from benchmarks.compare import load_plan

    plans = {path.stem: load_plan(path) for path in (ROOT / "benchmarks" / "plans").glob("*.yaml")}
    checked = 0
    for path in sorted((ROOT / "benchmarks" / "results").glob("*/*/seed*/result.json")):
        folder, variant = path.parents[2].name, path.parents[1].name
        plan = next((plans[name] for name in sorted(plans, key=len, reverse=True) if folder.startswith(name)), None)
        assert plan is not None and variant in plan["variants"], path.relative_to(ROOT)
        config = json.loads(path.read_text())["config"]
        for keys, value in _pinned(plan["variants"][variant].get("args", [])).items():
            got = config
            for key in keys:
                got = got[key]
            assert got == value, (str(path.relative_to(ROOT)), ".".join(keys), got, value)
            checked += 1
    assert checked > 0
