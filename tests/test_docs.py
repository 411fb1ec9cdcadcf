"""The repository explains itself: its docs exist where they are cited, nothing cites a
file the repository does not hold, and the README stays short and in step with the code."""

from __future__ import annotations

import re

import pytest

from agent.spec import SECTIONS, schema_markdown
from flowswarm.cli import main
from tests.helpers import REPO

TEXT_FILES = [p for pattern in ("*.md", "*.py", "*.toml") for p in REPO.rglob(pattern)
              if ".venv" not in p.parts and "runs" not in p.parts and ".git" not in p.parts]


def test_every_cited_doc_exists_and_every_cited_method_section_is_there():
    method = (REPO / "docs" / "method.md").read_text()
    headings = set(re.findall(r"^##+ (\d+b?) ", method, flags=re.MULTILINE))
    for path in TEXT_FILES:
        text = path.read_text(errors="replace")
        for name in re.findall(r"docs/([a-z_]+\.md)", text):
            assert (REPO / "docs" / name).is_file(), f"{path} cites docs/{name}"
        for number in re.findall(r"docs/method\.md, sections? (\d+b?)", text):
            assert number in headings, f"{path} cites docs/method.md section {number}"


def test_nothing_cites_a_document_the_repository_does_not_hold():
    for path in TEXT_FILES:
        if path.name == "test_docs.py":
            continue
        text = path.read_text(errors="replace")
        for outside in ("SPEC.md", "DESIGN.md", "SPEC section", "shared/seed", "../shared"):
            assert outside not in text, f"{path} cites {outside!r}"


def test_the_readme_is_short_and_lists_the_run_file_sections_of_the_schema():
    readme = (REPO / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    listed = re.search(r"Sections: (.*?)\.", readme, flags=re.DOTALL)
    assert listed, "the README lists the run file's sections"
    named = re.findall(r"`(\w+)`", listed.group(1))
    assert named == list(SECTIONS), f"README sections {named} != schema {list(SECTIONS)}"


def test_a_licence_is_there_and_matches_the_package_metadata():
    licence = (REPO / "LICENSE").read_text()
    assert "Apache License" in licence and "Version 2.0" in licence
    assert 'license = { text = "Apache-2.0" }' in (REPO / "pyproject.toml").read_text()


def test_every_docs_page_is_linked_from_the_readme():
    readme = (REPO / "README.md").read_text()
    for page in sorted((REPO / "docs").glob("*.md")):
        assert f"docs/{page.name}" in readme, f"README does not link docs/{page.name}"


NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def test_the_readme_shows_what_flowswarm_sim_prints(tmp_path, capsys):
    readme = (REPO / "README.md").read_text()
    shown = re.search(r"```\n(fig2: N=12 .*?)\n```", readme, flags=re.DOTALL)
    assert shown, "the README shows the output of flowswarm sim"
    assert main(["sim", "--scenario", "fig2", "--out", str(tmp_path / "fig2")]) == 0
    printed = capsys.readouterr().out.replace(str(tmp_path), "runs").splitlines()
    expected = shown.group(1).splitlines()
    # every line's words as printed, and every figure within the last printed digit (a
    # machine's BLAS may round the last bit otherwise); only the wall time may differ
    for line, shown_line in zip(printed[-len(expected):], expected, strict=True):
        line, shown_line = (re.sub(r"wall=\S+", "", text) for text in (line, shown_line))
        assert NUMBER.sub("#", line) == NUMBER.sub("#", shown_line), (line, shown_line)
        for value, shown_value in zip(NUMBER.findall(line), NUMBER.findall(shown_line),
                                      strict=True):
            assert float(value) == pytest.approx(float(shown_value), rel=2e-3, abs=1e-15), (
                line, shown_line)


def test_flowswarm_keys_names_the_keys_of_a_flow_that_changes(capsys):
    assert main(["keys"]) == 0
    out = capsys.readouterr().out
    for key in ("flow.turn", "flow.strength", "flow.epsilon", "flow.period"):
        assert key in out
    page = (REPO / "docs" / "configuration.md").read_text()
    assert "| `turn` |" in page and "| `strength` |" in page


def test_the_configuration_page_holds_the_schemas_table_of_every_key(capsys):
    page = (REPO / "docs" / "configuration.md").read_text()
    assert schema_markdown() in page, "regenerate the table: flowswarm keys --markdown"
    assert main(["keys", "--markdown"]) == 0
    assert capsys.readouterr().out.strip() == schema_markdown()
    assert "| `engine.kernel` | string | `\"auto\"` |" in schema_markdown()


def test_sim_refuses_bad_input_in_one_line_without_being_told_where_to_write(
        tmp_path, monkeypatch, capsys):
    """``--out`` defaults to runs/<scenario>: a refused run says why in one line (not
    argparse's complaint about a missing --out) and writes nothing."""
    monkeypatch.chdir(tmp_path)
    assert main(["sim", "--set", "formation.gain=-1"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == ["flowswarm sim: error: preset fig2: formation.gain must be > 0, got -1.0"]
    assert not (tmp_path / "runs").exists()


def test_the_wire_page_holds_the_codes_rejections_and_counters():
    """docs/wire.md's rejection table and counter list are made from agent.codec, and the
    code counts nothing the list does not name."""
    from agent.codec import COUNTERS, counter_list, rejection_table

    page = (REPO / "docs" / "wire.md").read_text()
    assert rejection_table() in page, "regenerate docs/wire.md's table from codec.REJECTIONS"
    assert counter_list() in page, "regenerate docs/wire.md's counters from codec.COUNTERS"
    families = {name.split("<")[0] for name in COUNTERS if "<" in name}
    counted = set()
    for path in [*(REPO / "agent").glob("*.py"), *(REPO / "simworld").glob("*.py")]:
        text = path.read_text()
        counted |= set(re.findall(r"counters\[\"([a-z_]+)\"\]", text))
        counted |= {f"{stem}_" for stem in re.findall(r"counters\[f\"([a-z_]+)_\{", text)}
    assert counted, "the scan found the counters"
    unnamed = {name for name in counted
               if name not in COUNTERS and not any(name.startswith(f) for f in families)}
    assert not unnamed, f"counted but not in codec.COUNTERS: {sorted(unnamed)}"
