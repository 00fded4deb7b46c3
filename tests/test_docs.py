from runtime.config_doc import render


def test_config_reference_is_current(repo):
    doc = (repo / "docs" / "config.md").read_text()
    assert doc == render(), "docs/config.md is stale: run `ugv config doc > docs/config.md`"


def test_readme_quick_start_is_two_make_targets(repo):
    readme = (repo / "README.md").read_text()
    block = readme.split("## Quick start", 1)[1].split("```")[1]
    commands = [line.split("#")[0].strip() for line in block.strip().splitlines()]
    assert commands == ["make demo", "make test"]
    makefile = (repo / "Makefile").read_text()
    assert "\ndemo:" in makefile and "\ntest:" in makefile
    assert "make test" in (repo / ".ci" / "run").read_text()
