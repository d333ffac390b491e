"""The public API (`drat_cli.plugin`) is documented, in docs/plugins.md's reference
section, generated from its docstrings: the section cannot drift from the code."""

from __future__ import annotations

import re
from pathlib import Path

from drat_cli import plugin, plugin_docs

DOCS = Path(__file__).resolve().parents[1] / "docs" / "plugins.md"


def committed() -> str:
    section = plugin_docs.committed_section(DOCS.read_text(encoding="utf-8"))
    assert section is not None, f"{DOCS} has no reference section (its markers are missing)"
    return section


def test_every_public_name_has_a_docstring():
    assert plugin_docs.undocumented() == []
    for name in plugin.__all__:
        doc = plugin_docs.documentation(name)
        assert doc is not None and len(doc.split()) >= 5, name


def test_every_public_name_is_in_the_reference_section():
    headings = set(re.findall(r"^#### `([^`]+)`$", committed(), flags=re.MULTILINE))
    missing = [n for n in plugin.__all__ if n not in headings]
    assert missing == [], f"not in docs/plugins.md's reference: {missing}"
    stale = sorted(headings - set(plugin.__all__))
    assert stale == [], f"in docs/plugins.md's reference but not public: {stale}"


def test_the_committed_section_is_the_generated_one():
    assert committed() == plugin_docs.render(), (
        "docs/plugins.md's reference section differs from the docstrings; regenerate it "
        "with `python -m drat_cli.plugin_docs`"
    )
    assert plugin_docs.main(["--check", "--file", str(DOCS)]) == 0


def test_the_public_module_covers_what_a_base_needs():
    for name in (
        "SampleTransfer",
        "TransferSettings",
        "WindowCritic",
        "WindowValues",
        "TransferRows",
        "TaskBuffers",
        "transition_fields",
        "TaskSet",
        "TransferBatch",
        "TransferWindows",
        "Episodes",
        "transfer_batch",
        "step_rewards",
        "resolve_device",
        "to_device",
        "randn_like_on",
        "evaluation_tasks",
        "evaluation_generator",
        "evaluation_result",
        "random_streams",
        "streams_state",
        "load_streams_state",
    ):
        assert name in plugin.__all__, name
        assert hasattr(plugin, name), name
    assert len(set(plugin.__all__)) == len(plugin.__all__)


def test_a_missing_docstring_and_a_stale_section_are_caught(tmp_path, monkeypatch):
    def undocumented_helper():
        pass

    monkeypatch.setattr(plugin, "undocumented_helper", undocumented_helper, raising=False)
    monkeypatch.setattr(plugin, "__all__", [*plugin.__all__, "undocumented_helper"])
    assert plugin_docs.undocumented() == ["undocumented_helper"]
    assert plugin_docs.main(["--check", "--file", str(DOCS)]) == 1
    monkeypatch.undo()
    stale = tmp_path / "plugins.md"
    stale.write_text(DOCS.read_text(encoding="utf-8").replace("`TaskSet`", "`TaskSet2`", 1))
    assert plugin_docs.main(["--check", "--file", str(stale)]) == 1
    assert plugin_docs.main(["--file", str(stale)]) == 0  # rewrites the section
    assert plugin_docs.main(["--check", "--file", str(stale)]) == 0
